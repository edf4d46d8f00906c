"""What every script does around its one library call: a clear one-line error instead of a traceback."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable

USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, KeyError, PermissionError)


def run_cli(main: Callable, args) -> None:
    """Runs `main(args)`; a user error prints `error: <message>` and exits 2 (CNAV_TRACEBACK=1 shows it all)."""
    try:
        main(args)
    except USER_ERRORS as e:
        if os.environ.get("CNAV_TRACEBACK"):
            raise
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"error: {msg}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
