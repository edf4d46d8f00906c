# journal section 21: the stop walk adopted on val_unseen (56.0 > 55.3) -> eval houses, 2 seeds x decoding seeds 0-3
set -e
cd /work/eval_tree
export PYTHONPATH=/work/eval_tree
PY=/work/main/.venv/bin/python
for d in 0 1 2 3; do for s in 0 1; do
  out=runs/walk/x3r3_s${s}_eval_t0.3_walk0.8.json; [ $d != 0 ] && out=runs/walk/x3r3_s${s}_eval_t0.3_walk0.8_d${d}.json
  [ -f $out ] && continue
  date
  $PY scripts/evaluate_policy.py --checkpoint benchmarks/stage1/bev_effnet_search_x3_cues_dagger3_sample_gate03_s${s}_eval/policy.pt --backbones assets/backbones_efficientnet --split hm3d --preset small_x3 --stages 1 --house-range eval --decoding sample --stop-gate 0.3 --stop-threshold 0.3 --stop-walk 0.8 --workers 2 --seed $d --out $out --no-progress | tail -3
done; done
date
echo WALK_EVAL_DONE
