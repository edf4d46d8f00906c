#!/bin/bash
# Journal section 21 (walk_val.sh and walk_eval.sh beside it made the evaluations): each stop-walk evaluation of runs/walk/ as a record under benchmarks/stage1/ (draw 0)
# or benchmarks/stage1_draws/ (draws 1-3).
set -eu
cd /work/main
name=bev_effnet_search_x3_cues_dagger3_sample_gate03
for f in runs/walk/*.json; do
  b=$(basename $f .json)              # x3r3_s<seed>_<range>_t0.3_walk0.8[_d<d>]
  s=$(echo $b | sed -E 's/^x3r3_s([0-9]+)_.*/\1/')
  range=$(echo $b | sed -E 's/^x3r3_s[0-9]+_(val_unseen|eval)_.*/\1/')
  d=$(echo $b | sed -nE 's/.*_d([0-9]+)$/\1/p'); d=${d:-0}
  orig=benchmarks/stage1/${name}_s${s}_eval
  out=benchmarks/stage1/${name}_thresh03_walk08_s${s}_${range}; [ $d != 0 ] && out=benchmarks/stage1_draws/${name}_thresh03_walk08_s${s}_${range}_d${d}
  setting=$(.venv/bin/python -c "import json;print(json.load(open('$orig/summary.json'))['setting'].replace('stop gate 0.3', 'stop gate 0.3 + stop threshold 0.3 + stop walk 0.8 m'))")
  cmd="python scripts/evaluate_policy.py --checkpoint $orig/policy.pt --backbones assets/backbones_efficientnet --split hm3d --preset small_x3 --stages 1 --house-range $range --decoding sample --stop-gate 0.3 --stop-threshold 0.3 --stop-walk 0.8 --workers 2 --seed $d --out $f (the committed checkpoint of $orig; journal 2026-12-18-efficientnet-stage1.md section 21)"
  .venv/bin/python scripts/record_stage1.py --evaluation $f --arch bev --setting "$setting" --seed $s \
    --house-range $range --command "$cmd" --out $out --train-summary $orig/summary.json > /dev/null
  echo "$out"
done
