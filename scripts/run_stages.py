"""One continual ObjectNav experiment over four stages (collects demos if missing; resumable).

    python scripts/run_stages.py --arch llm                       # C-Nav, hm3d split, tiny preset
    python scripts/run_stages.py --arch transformer --method finetune --preset small
    python scripts/run_stages.py --arch rnn --method cnav --ablation no_kd --stage-order 4 3 2 1
    python scripts/run_stages.py --arch bev --method my_project.strategies:AnchorStrategy   # your own strategy

Every field of `continual.runner.RunConfig` is a flag (its groups: `agents.config`).
"""

from __future__ import annotations

from agents.config import cli_config
from cnav_sapien.cli import run_cli
from continual.runner import RunConfig


def main(cfg: RunConfig) -> None:
    from continual.runner import run_stages
    from continual.tables import format_results_table
    from continual.timing import format_breakdown, run_breakdown

    results = run_stages(cfg)
    print(format_results_table(results))
    breakdown = run_breakdown([stage.get("timing_s") for stage in results["stages"]])
    if breakdown is not None:  # where the run's time went (also in its report.md)
        print("\n".join(["", *format_breakdown(breakdown)]))


if __name__ == "__main__":
    run_cli(main, cli_config(RunConfig, description=__doc__))
