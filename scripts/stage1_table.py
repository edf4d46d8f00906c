"""README's stage-1 table, generated from the committed records under benchmarks/stage1/.

    python scripts/stage1_table.py            # print the table
    python scripts/stage1_table.py --write    # replace the table between README's stage1-table markers

tests/test_stage1_records.py checks that README's table equals the generated one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    records: Path = Path("benchmarks/stage1")
    """folder of stage-1 records (one sub-folder each, with summary.json)"""
    readme: Path = Path("README.md")
    """README whose table --write replaces"""
    write: bool = False
    """replace README's table instead of printing it"""


def main(args: Args) -> None:
    from continual.stage1_records import format_stage1_table, read_stage1_records, replace_readme_stage1_table

    table = format_stage1_table(read_stage1_records(args.records))
    if args.write:
        args.readme.write_text(replace_readme_stage1_table(args.readme.read_text(), table))
    else:
        print(table)


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))
