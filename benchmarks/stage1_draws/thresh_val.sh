#!/bin/bash
# Journal section 19: stop thresholds under sampled decoding on val_unseen (pre-registered), small_x3 round 3,
# both training seeds, decoding seed 0. Ran as `thresh_val.sh 0.15 0.3`, then `thresh_val.sh 0.5`.
set -u
cd "$(dirname "$0")/../.."  # the repository root
mkdir -p runs/thresh
name=bev_effnet_search_x3_cues_dagger3_sample_gate03
for t in "$@"; do for s in 0 1; do
  out=runs/thresh/x3r3_s${s}_val_unseen_t${t}.json
  [ -f $out ] && continue
  echo "$(date +%T) start $out"
  .venv/bin/python scripts/evaluate_policy.py --checkpoint benchmarks/stage1/${name}_s${s}_eval/policy.pt \
    --backbones assets/backbones_efficientnet --split hm3d --preset small_x3 --stages 1 --house-range val_unseen \
    --decoding sample --stop-gate 0.3 --stop-threshold $t --workers 2 --seed 0 --out $out.tmp --no-progress && mv $out.tmp $out
  echo "$(date +%T) end $out"
done; done
echo ALLDONE
