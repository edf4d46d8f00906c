"""Train one architecture on one stage by behaviour cloning and evaluate it in unseen houses.

    python scripts/train_policy.py --arch transformer --split hm3d --stage 1 --preset small

Every field of `agents.single_stage.SingleStageConfig` is a flag (its groups: `agents.config`).
"""

from __future__ import annotations

from agents.config import cli_config
from agents.single_stage import SingleStageConfig
from cnav_sapien.cli import run_cli


def main(cfg: SingleStageConfig) -> None:
    from agents.single_stage import train_single_stage
    from continual.tables import format_single_stage_table

    print(format_single_stage_table(train_single_stage(cfg)))


if __name__ == "__main__":
    run_cli(main, cli_config(SingleStageConfig, description=__doc__))
