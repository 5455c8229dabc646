"""The one-line error contract of every command line (`train`, `deploy`, `fake-robot`, ...): a bad argument
prints `PROG: error: ...` on one line and exits 2, never a usage block or a traceback. Stdlib only."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence


class OneLineParser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage block) and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def exit_code(main: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None) -> int:
    """`main(argv)`'s return value, or the exit code its parser raised (0 for --help, 2 for a bad argument)."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else 1
