# after round 3 of seed 0 (pid 22676): seed 1 of small_x3 (BC, DAgger rounds 1-3, eval houses), then the ensembles
set -x
cd "$(dirname "$0")/../../.."   # the repository root (this script lives in its benchmarks/stage1 record)
PY=.venv/bin/python
# (on this machine it first waited for seed 0's round 3)
date
set -e
time $PY scripts/train_policy.py --arch bev --split hm3d --stage 1 --preset small_x3 --demo-expert search \
  --length-buckets 8 --backbones assets/backbones_efficientnet --goal-cues --no-baselines \
  --eval-house-range val_unseen --eval-episodes-per-category 1 --decoding sample --stop-gate 0.3 --seed 1 --collect-workers 2 \
  --eval-workers 2 --torch-threads 2 --epochs 10 --out runs/x3_bc_s1
date
time $PY scripts/dagger.py --checkpoint runs/x3_bc_s1/single__bev__hm3d__stage1__small_x3__1/policy.pt \
  --preset small_x3 --stage 1 --demo-expert search --length-buckets 8 --episodes-per-category 150 \
  --max-steps 300 --collect-workers 2 --eval-workers 2 --rounds 3 --backbones assets/backbones_efficientnet \
  --decoding sample --stop-gate 0.3 --seed 1 --torch-threads 2 --epochs 2 --eval-house-range val_unseen \
  --eval-episodes-per-category 1 --out runs/x3_dagger_s1
date
time $PY scripts/evaluate_policy.py --checkpoint runs/x3_dagger_s1/round_3/policy.pt --backbones assets/backbones_efficientnet \
  --split hm3d --preset small_x3 --stages 1 --house-range eval --decoding sample --stop-gate 0.3 --workers 2 --seed 1 \
  --out runs/x3_dagger_s1/eval_r3.json
date
time $PY scripts/evaluate_policy.py --checkpoint runs/x3_dagger_s1/round_2/policy.pt --backbones assets/backbones_efficientnet \
  --split hm3d --preset small_x3 --stages 1 --house-range eval --decoding sample --stop-gate 0.3 --workers 2 --seed 1 \
  --out runs/x3_dagger_s1/eval_r2.json
date
