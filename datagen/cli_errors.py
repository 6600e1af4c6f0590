"""Turn library errors into the exit codes of DESIGN §4: 0 ok, 2 bad input (one line), 1 unexpected."""

from __future__ import annotations

import sys
from typing import Callable

from .schema import InputError

__all__ = ["run_cli"]


def run_cli(main: Callable[[list[str] | None], int | None], argv: list[str] | None = None) -> int:
    """Call ``main(argv)``; ``InputError`` (and ``FileNotFoundError``) give one stderr line and code 2."""
    try:
        code = main(argv)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"error: {exc.filename or exc}: no such file", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(code or 0)
