# rebuild small_x3 stage 1 after the machine change (data/ and runs/ lost), then BC -> DAgger round 1 -> eval houses, seed 0
set -ex
cd "$(dirname "$0")/../../.."   # the repository root (this script lives in its benchmarks/stage1 record)
PY=.venv/bin/python
date
time $PY scripts/collect_demos.py --split hm3d --preset small_x3 --stages 1 --expert search --seed 0 --workers 2
date
time $PY scripts/train_policy.py --arch bev --split hm3d --stage 1 --preset small_x3 --demo-expert search \
  --length-buckets 8 --backbones assets/backbones_efficientnet --goal-cues --no-baselines \
  --eval-house-range val_unseen --eval-episodes-per-category 1 --decoding sample --stop-gate 0.3 --seed 0 --collect-workers 2 \
  --eval-workers 2 --torch-threads 2 --epochs 10 --out runs/x3_bc_s0
date
time $PY scripts/dagger.py --checkpoint runs/x3_bc_s0/single__bev__hm3d__stage1__small_x3__0/policy.pt \
  --preset small_x3 --stage 1 --demo-expert search --length-buckets 8 --episodes-per-category 150 \
  --max-steps 300 --collect-workers 2 --eval-workers 2 --rounds 1 --backbones assets/backbones_efficientnet \
  --decoding sample --stop-gate 0.3 --seed 0 --torch-threads 2 --epochs 2 --eval-house-range val_unseen \
  --eval-episodes-per-category 1 --out runs/x3_dagger_s0
date
time $PY scripts/evaluate_policy.py --checkpoint runs/x3_dagger_s0/round_1/policy.pt --backbones assets/backbones_efficientnet \
  --split hm3d --preset small_x3 --stages 1 --house-range eval --decoding sample --stop-gate 0.3 --workers 2 --seed 0 \
  --out runs/x3_dagger_s0/eval_r1.json
date
