"""Turn library errors into the exit codes of DESIGN §4: 0 ok, 2 bad input (one line), 1 unexpected.

File-system errors on the user's paths are one line too: an unusable path (permission, read-only file
system, a file where a folder is expected) is bad input (2); a full disk, a quota or a file-size limit
(``ulimit -f``) is exit code 1, whether it is found before writing or while writing. An array that would
be written with NaN or Inf (``datagen.outputs.NonFiniteOutput``) is one line and exit code 1. A signal that
stopped a command after it saved its work (``datagen.errors.Interrupted``) is one line and 128 + signal.
"""

from __future__ import annotations

import errno
import sys
from typing import Callable

from .outputs import DISK_ERRNOS, NonFiniteOutput
from .errors import InputError, Interrupted

__all__ = ["run_cli"]

_ONE_LINE_ERRNOS = (errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOTDIR, errno.EISDIR, errno.EEXIST,
                    *DISK_ERRNOS)
"""OSErrors reported as one line (the user must free space or pick another path); others keep a traceback."""


def run_cli(main: Callable[[list[str] | None], int | None], argv: list[str] | None = None) -> int:
    """Call ``main(argv)``; ``InputError`` (and ``FileNotFoundError``) give one stderr line and code 2;
    file-system errors of ``_ONE_LINE_ERRNOS`` one line and code 2 (1 for a full disk or size limit)."""
    try:
        code = main(argv)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"error: {exc.filename or exc}: no such file", file=sys.stderr)
        return 2
    except OSError as exc:
        if exc.errno not in _ONE_LINE_ERRNOS:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 1 if exc.errno in DISK_ERRNOS else 2
    except NonFiniteOutput as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except Interrupted as exc:
        print(f"interrupted: {exc}", file=sys.stderr)
        return 128 + exc.signum
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(code or 0)
