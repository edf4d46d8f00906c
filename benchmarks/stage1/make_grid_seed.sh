#!/bin/bash
# The HM3D grid's stage-1 policy for one more training seed, by the recipe of seeds 0 and 1 (their records'
# command.txt): behaviour cloning on `small`'s searching-expert demonstrations with goal cues, a DAgger round
# from it (greedy rollouts), a second round from round 1's checkpoint (sampled decoding + stop gate 0.3, on the
# demonstrations and round 2's states), evaluated on the eval houses with sampled decoding + stop gate 0.3 and
# committed as benchmarks/stage1/bev_effnet_search_cues_dagger2_sample_gate03_s<seed>_eval/ (policy.pt included),
# the checkpoint `run_benchmark.py --first-stage-policy '..._s{seed}_eval/policy.pt'` reads.
#
#   bash benchmarks/stage1/make_grid_seed.sh 2      # about 1.5 h on 2 cores (86 min for seed 2); resumable
#
# Run it from a frozen worktree of a commit (docs/experiments/2026-12-21-hm3d-small-grid.md, "Fifth run"), with
# PYTHONPATH set to that worktree and PY to the project's python; data/ and runs/ are those of the worktree.
set -eu
seed=${1:?usage: make_grid_seed.sh <training seed>}
PY=${PY:-.venv/bin/python}
backbones=assets/backbones_efficientnet
bc=runs/eff_cues/single__bev__hm3d__stage1__small__${seed}
r1=runs/dagger_eff_s${seed}
r2=runs/dagger_r2_s${seed}
eval_json=$r2/sample_gate03_eval.json
out=benchmarks/stage1/bev_effnet_search_cues_dagger2_sample_gate03_s${seed}_eval
dagger="--preset small --stage 1 --demo-expert search --length-buckets 8 --episodes-per-category 150 --max-steps 300 --collect-workers 2 --eval-workers 2 --rounds 1 --seed $seed --eval-episodes-per-category 1 --backbones $backbones"

cmd_bc="python scripts/train_policy.py --arch bev --split hm3d --stage 1 --preset small --demo-expert search --length-buckets 8 --backbones $backbones --goal-cues --no-baselines --eval-house-range eval --seed $seed --out runs/eff_cues"
cmd_r1="python scripts/dagger.py --checkpoint $bc/policy.pt $dagger --out $r1"
cmd_r2="python scripts/dagger.py --checkpoint $r1/round_1/policy.pt $dagger --decoding sample --stop-gate 0.3 --torch-threads 2 --out $r2"
cmd_eval="python scripts/evaluate_policy.py --checkpoint $r2/round_1/policy.pt --backbones $backbones --split hm3d --preset small --stages 1 --house-range eval --decoding sample --stop-gate 0.3 --workers 2 --seed $seed --out $eval_json"

run() { echo "$(date -u +%H:%M:%S) $1"; eval "${1/python/$PY}"; }
[ -f $bc/policy.pt ] && [ -f $bc/summary.json ] || run "$cmd_bc"
[ -f $r1/round_1/done.json ] || run "$cmd_r1"
[ -f $r2/round_1/done.json ] || run "$cmd_r2"
[ -f $eval_json ] || run "$cmd_eval"
$PY scripts/record_stage1.py --evaluation $eval_json --train-summary $r2/round_1/result.json --arch bev \
  --setting "EfficientNet-Lite0 l15 mean, search demos, goal cues; DAgger round 2 (from round 1's checkpoint); sampled decoding + stop gate 0.3" \
  --seed $seed --house-range eval --command "$cmd_bc && $cmd_r1 && $cmd_r2 && $cmd_eval (benchmarks/stage1/make_grid_seed.sh $seed)" \
  --out $out --checkpoint $r2/round_1/policy.pt > /dev/null
echo "$(date -u +%H:%M:%S) recorded $out: commit it, then add the seed to the grid command (README, rung 3)"
