#!/bin/bash
# Journal section 18: each decoding draw of runs/draws/ as a record under benchmarks/stage1_draws/.
set -eu
cd "$(dirname "$0")/../.."  # the repository root
for rec in x3r3 smallr2; do
  if [ $rec = x3r3 ]; then name=bev_effnet_search_x3_cues_dagger3_sample_gate03; preset=small_x3;
  else name=bev_effnet_search_cues_dagger2_sample_gate03; preset=small; fi
  for s in 0 1; do for d in 1 2 3; do
    ev=runs/draws/${rec}_s${s}_d${d}.json
    [ -f $ev ] || continue
    orig=benchmarks/stage1/${name}_s${s}_eval
    setting=$(.venv/bin/python -c "import json;print(json.load(open('$orig/summary.json'))['setting'])")
    cmd="python scripts/evaluate_policy.py --checkpoint $orig/policy.pt --backbones assets/backbones_efficientnet --split hm3d --preset $preset --stages 1 --house-range eval --decoding sample --stop-gate 0.3 --workers 2 --seed $d --out $ev (decoding draw $d of the committed checkpoint of $orig; journal 2026-12-18-efficientnet-stage1.md section 18)"
    .venv/bin/python scripts/record_stage1.py --evaluation $ev --arch bev --setting "$setting" --seed $s \
      --house-range eval --command "$cmd" --out benchmarks/stage1_draws/${name}_s${s}_eval_d${d} \
      --train-summary $orig/summary.json > /dev/null
  done; done
done
.venv/bin/python scripts/stage1_table.py --records benchmarks/stage1_draws --readme None --write
