#!/bin/bash
# Journal section 18: decoding draws 1-3 of the committed stage-1 checkpoints (pre-registered).
set -u
cd "$(dirname "$0")/../.."  # the repository root
mkdir -p runs/draws
for rec in x3r3 smallr2; do
  if [ $rec = x3r3 ]; then name=bev_effnet_search_x3_cues_dagger3_sample_gate03; preset=small_x3;
  else name=bev_effnet_search_cues_dagger2_sample_gate03; preset=small; fi
  for s in 0 1; do for d in 1 2 3; do
    out=runs/draws/${rec}_s${s}_d${d}.json
    [ -f $out ] && continue
    echo "$(date +%T) start $out"
    .venv/bin/python scripts/evaluate_policy.py --checkpoint benchmarks/stage1/${name}_s${s}_eval/policy.pt \
      --backbones assets/backbones_efficientnet --split hm3d --preset $preset --stages 1 --house-range eval \
      --decoding sample --stop-gate 0.3 --workers 2 --seed $d --out $out.tmp --no-progress && mv $out.tmp $out
    echo "$(date +%T) end $out rc=$?"
  done; done
done
echo ALLDONE
