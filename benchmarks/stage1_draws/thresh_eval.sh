#!/bin/bash
# Journal section 19: after `thresh_val.sh 0.15 0.3`, the threshold the pre-registered rule chooses (the higher
# two-seed val_unseen mean, if above t = 0's 52.0) on eval houses: 2 training seeds x decoding seeds 0-3.
set -u
cd "$(dirname "$0")/../.."  # the repository root
T=$(.venv/bin/python - <<'PY'
import json
best = None
for t in ("0.15", "0.3"):
    m = sum(json.load(open(f"runs/thresh/x3r3_s{s}_val_unseen_t{t}.json"))["sr"] for s in (0, 1)) / 2
    if m > 52.0 and (best is None or m > best[1]):
        best = (t, m)
print(best[0] if best else "none")
PY
)
echo "chosen: $T"
[ "$T" = none ] && { echo ALLDONE; exit 0; }
name=bev_effnet_search_x3_cues_dagger3_sample_gate03
for d in 0 1 2 3; do for s in 0 1; do
  out=runs/thresh/x3r3_s${s}_eval_t${T}_d${d}.json; [ $d = 0 ] && out=runs/thresh/x3r3_s${s}_eval_t${T}.json
  [ -f $out ] && continue
  echo "$(date +%T) start $out"
  .venv/bin/python scripts/evaluate_policy.py --checkpoint benchmarks/stage1/${name}_s${s}_eval/policy.pt \
    --backbones assets/backbones_efficientnet --split hm3d --preset small_x3 --stages 1 --house-range eval \
    --decoding sample --stop-gate 0.3 --stop-threshold $T --workers 2 --seed $d --out $out.tmp --no-progress && mv $out.tmp $out
  echo "$(date +%T) end $out"
done; done
echo ALLDONE
