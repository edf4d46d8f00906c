"""Rebuild `assets/sh3d_manifest.json` and `assets/CREDITS.md` from the installed Sweet Home 3D furniture.

    python scripts/build_sh3d_manifest.py            # writes both files
    python scripts/build_sh3d_manifest.py --convert  # also converts every model and prints the numbers
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.sh3d import build_and_report


@dataclass
class Args:
    furniture: Path | None = None
    """folder of the `.sh3f` libraries (None: /usr/share/sweethome3d/furniture or $CNAV_SH3D_DIR)"""
    manifest: Path | None = None
    """manifest to write (None: assets/sh3d_manifest.json)"""
    credits: Path | None = None
    """credits file to write (None: assets/CREDITS.md)"""
    convert: bool = False
    """also convert every model into the asset cache and print faces before / after and seconds"""
    workers: int = 1
    """processes converting models in parallel (with --convert)"""


if __name__ == "__main__":
    args = tyro.cli(Args)
    build_and_report(
        furniture=args.furniture, manifest=args.manifest, credits=args.credits, convert=args.convert,
        workers=args.workers,
    )
