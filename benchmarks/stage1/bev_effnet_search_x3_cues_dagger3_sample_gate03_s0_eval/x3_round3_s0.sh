# DAgger round 3 on small_x3 seed 0 (resumes runs/x3_dagger_s0 after round 2), eval houses then val_unseen
set -ex
cd "$(dirname "$0")/../../.."   # the repository root (this script lives in its benchmarks/stage1 record)
PY=.venv/bin/python
date
time $PY scripts/dagger.py --checkpoint runs/x3_bc_s0/single__bev__hm3d__stage1__small_x3__0/policy.pt \
  --preset small_x3 --stage 1 --demo-expert search --length-buckets 8 --episodes-per-category 150 \
  --max-steps 300 --collect-workers 2 --eval-workers 2 --rounds 3 --backbones assets/backbones_efficientnet \
  --decoding sample --stop-gate 0.3 --seed 0 --torch-threads 2 --epochs 2 --eval-house-range val_unseen \
  --eval-episodes-per-category 1 --out runs/x3_dagger_s0
date
time $PY scripts/evaluate_policy.py --checkpoint runs/x3_dagger_s0/round_3/policy.pt --backbones assets/backbones_efficientnet \
  --split hm3d --preset small_x3 --stages 1 --house-range eval --decoding sample --stop-gate 0.3 --workers 2 --seed 0 \
  --out runs/x3_dagger_s0/eval_r3.json
date
time $PY scripts/evaluate_policy.py --checkpoint runs/x3_dagger_s0/round_3/policy.pt --backbones assets/backbones_efficientnet \
  --split hm3d --preset small_x3 --stages 1 --house-range val_unseen --decoding sample --stop-gate 0.3 --workers 2 --seed 0 \
  --out runs/x3_dagger_s0/val_unseen_r3.json
date
