"""Turn one stage-1 evaluation into a committed record under benchmarks/stage1/<name>/.

    python scripts/evaluate_policy.py --checkpoint runs/x/policy.pt --preset small --stages 1 --out runs/x/eval.json
    python scripts/record_stage1.py --evaluation runs/x/eval.json --train-summary runs/x/summary.json \
        --arch bev --setting "efficientnet, search demos, goal cues" --seed 0 --house-range eval \
        --command "python scripts/train_policy.py ... && python scripts/evaluate_policy.py ..." \
        --out benchmarks/stage1/bev_effnet_cues_s0_eval --checkpoint runs/x/policy.pt

Writes summary.json (arch, setting, seed, split, preset, house_range, episodes, sr, spl, sr_ci95, outcomes,
final BC loss, ...), episodes.json and command.txt, and with --checkpoint a copy of the policy as policy.pt
(under 20 MB; commit it: runs/ does not outlive the machine); prints the summary.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    evaluation: Path
    """evaluation JSON: evaluate_policy.py --out, a train_policy.py summary.json (its policy's result) or a
    DAgger round's round_<r>/result.json (its evaluation)"""
    arch: str
    """the policy's arch"""
    setting: str
    """what was trained how, in words (backbone, demonstrations, options)"""
    seed: int
    """training seed"""
    house_range: str
    """houses evaluated in: eval, val, val_unseen or train"""
    command: str
    """the commands that made it"""
    out: Path
    """record folder"""
    train_summary: Path | None = None
    """training facts (train steps, seconds, final BC loss): train_policy.py's summary.json, a DAgger round's
    result.json or a committed record's summary.json (re-evaluating its checkpoint; None: those in
    --evaluation, if any)"""
    checkpoint: Path | None = None
    """the evaluated policy checkpoint, copied into the record as policy.pt (refused at 20 MB or more; None:
    the record holds no checkpoint)"""


def main(args: Args) -> None:
    from continual.stage1_records import evaluation_and_training, stage1_summary, write_stage1_record

    given_train = json.loads(args.train_summary.read_text()) if args.train_summary else None
    evaluation, train = evaluation_and_training(json.loads(args.evaluation.read_text()), given_train)
    summary = stage1_summary(evaluation, arch=args.arch, setting=args.setting, seed=args.seed,
                             house_range=args.house_range, train=train)
    write_stage1_record(args.out, summary, evaluation, args.command, checkpoint=args.checkpoint)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))
