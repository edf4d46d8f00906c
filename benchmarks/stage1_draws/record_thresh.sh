#!/bin/bash
# Journal section 19: each stop-threshold evaluation of runs/thresh/ as a record under benchmarks/stage1/.
set -eu
cd "$(dirname "$0")/../.."  # the repository root
name=bev_effnet_search_x3_cues_dagger3_sample_gate03
for f in runs/thresh/*.json; do
  b=$(basename $f .json)              # x3r3_s<seed>_<range>_t<t>[_d<d>]
  s=$(echo $b | sed -E 's/^x3r3_s([0-9]+)_.*/\1/')
  range=$(echo $b | sed -E 's/^x3r3_s[0-9]+_(val_unseen|eval)_.*/\1/')
  t=$(echo $b | sed -E 's/.*_t([0-9.]+).*/\1/')
  d=$(echo $b | sed -nE 's/.*_d([0-9]+)$/\1/p'); d=${d:-0}
  tag=thresh$(echo $t | tr -d .)
  orig=benchmarks/stage1/${name}_s${s}_eval
  out=benchmarks/stage1/${name}_${tag}_s${s}_${range}; [ $d != 0 ] && out=benchmarks/stage1_draws/${name}_${tag}_s${s}_${range}_d${d}
  setting=$(.venv/bin/python -c "import json;print(json.load(open('$orig/summary.json'))['setting'].replace('stop gate 0.3', 'stop gate 0.3 + stop threshold $t'))")
  cmd="python scripts/evaluate_policy.py --checkpoint $orig/policy.pt --backbones assets/backbones_efficientnet --split hm3d --preset small_x3 --stages 1 --house-range $range --decoding sample --stop-gate 0.3 --stop-threshold $t --workers 2 --seed $d --out $f (the committed checkpoint of $orig; journal 2026-12-18-efficientnet-stage1.md section 19)"
  .venv/bin/python scripts/record_stage1.py --evaluation $f --arch bev --setting "$setting" --seed $s \
    --house-range $range --command "$cmd" --out $out --train-summary $orig/summary.json > /dev/null
  echo "$out"
done
