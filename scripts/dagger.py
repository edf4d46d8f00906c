"""DAgger from a behaviour-cloned checkpoint: roll it out in train houses, label its states with the expert,
train on demonstrations + labelled states, evaluate; repeat for --rounds (resumable).

    python scripts/dagger.py --checkpoint runs/x/single__bev__hm3d__stage1__small__0/policy.pt \\
        --preset small --stage 1 --demo-expert search --length-buckets 8 --episodes-per-category 150 \\
        --collect-workers 2 --eval-workers 2 --out runs/dagger_bev

Evaluates on validation houses unless --eval-house-range eval (choose settings on validation houses).
Every field of `agents.dagger.DaggerConfig` is a flag (its groups: `agents.config`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from agents.config import cli_config
from agents.dagger import DaggerConfig
from cnav_sapien.cli import run_cli


@dataclass
class Output:
    json: bool = False
    """print the summary as JSON instead of the table"""


def main(parsed: tuple[DaggerConfig, Output]) -> None:
    from agents.dagger import format_dagger_table, run_dagger

    cfg, output = parsed
    summary = run_dagger(cfg)
    print(json.dumps(summary) if output.json else format_dagger_table(summary))


if __name__ == "__main__":
    run_cli(main, cli_config(DaggerConfig, Output, description=__doc__))
