# journal section 21: the stop walk on val_unseen, both seeds (pre-registered rule: adopt if the two-seed mean > 55.3)
set -e
cd /work/eval_tree
export PYTHONPATH=/work/eval_tree
PY=/work/main/.venv/bin/python
for s in 0 1; do
  date
  $PY scripts/evaluate_policy.py --checkpoint benchmarks/stage1/bev_effnet_search_x3_cues_dagger3_sample_gate03_s${s}_eval/policy.pt --backbones assets/backbones_efficientnet --split hm3d --preset small_x3 --stages 1 --house-range val_unseen --decoding sample --stop-gate 0.3 --stop-threshold 0.3 --stop-walk 0.8 --workers 2 --seed 0 --out runs/walk/x3r3_s${s}_val_unseen_t0.3_walk0.8.json --no-progress
done
date
echo WALK_DONE
