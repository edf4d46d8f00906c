"""README's stage-1 table, generated from the committed records under benchmarks/stage1/.

    python scripts/stage1_table.py            # print the table of every record
    python scripts/stage1_table.py --write    # README's table (eval houses) and benchmarks/stage1/README.md
    python scripts/stage1_table.py --records benchmarks/stage1_draws --readme None --write

tests/test_stage1_records.py checks that both equal the generated ones.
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
    readme: Path | None = Path("README.md")
    """README whose table --write replaces (None: only the records folder's README.md, e.g. for
    benchmarks/stage1_draws, whose decoding draws README does not list)"""
    write: bool = False
    """replace README's table (eval-house records) and write the records folder's README.md (all of them)
    instead of printing"""


def main(args: Args) -> None:
    from continual.stage1_records import (
        README_HOUSE_RANGES,
        RECORDS_INDEX,
        format_stage1_table,
        read_stage1_records,
        records_index,
        replace_readme_stage1_table,
    )

    records = read_stage1_records(args.records)
    if args.write:
        if args.readme is not None:
            table = format_stage1_table(records, README_HOUSE_RANGES)
            args.readme.write_text(replace_readme_stage1_table(args.readme.read_text(), table))
        (args.records / RECORDS_INDEX).write_text(records_index(records))
    else:
        print(format_stage1_table(records))


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))
