"""Output paths of every command: temporary names, parent folders, one writer at a time, finite arrays, write failures.

    from datagen.outputs import claim_output, check_output_parent, check_finite
    check_output_parent("runs/x/d.h5")          # pure check: the folder exists or can be created
    with claim_output("runs/x/d.h5"):           # creates runs/x, holds runs/x/.d.h5.lock
        ...write to a temporary name, check_finite(name, array), rename...

- ``atomic_path(final)`` is the temporary name in the same folder to write to and ``os.replace`` onto
  ``final`` when whole, so a file under its final name is always complete (DESIGN §3).
- ``write_json(path, obj)``: the one JSON writer of results and run files, through ``atomic_path``.
- ``claim_output(path)`` creates the missing parent folders of ``path`` (and removes them again when the
  block fails, so bad input leaves nothing behind) and holds an exclusive ``flock`` on ``.<name>.lock``
  next to ``path``: a second writer of the same output is refused with one line (``InputError``, exit 2)
  instead of both printing "Wrote" while one result is silently lost. The kernel drops the lock when the
  process dies, so a stale lock file left by a SIGKILL never blocks the next run; a clean exit removes it.
- ``check_finite`` raises ``NonFiniteOutput`` (exit 1, one line) before a temporary file is renamed onto
  the output, so no command ever writes NaN or Inf under a final name.
- ``write_failure`` turns the errors libraries raise on a full disk or a file-size limit (``ulimit -f``),
  which often carry no errno (safetensors' ``SafetensorError``, torch's ``RuntimeError``, HDF5's
  ``RuntimeError`` text), into ``OSError(ENOSPC | EFBIG | EDQUOT)``: one line and exit 1 on the command line.
"""

from __future__ import annotations

import errno
import io
import os
import resource
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from .errors import InputError

__all__ = ["NonFiniteOutput", "atomic_path", "write_json", "check_output_parent", "make_parents", "claim_output", "lock_path", "check_finite",
           "write_failure", "FailSafeFile", "DISK_ERRNOS"]

DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
"""A full disk, a quota, a file-size limit: reported as one line with exit code 1."""


class NonFiniteOutput(RuntimeError):
    """An array about to be written holds NaN or Inf: nothing was written (exit code 1, one line)."""


def atomic_path(final: str | os.PathLike) -> Path:
    """Temporary name in the same folder as ``final``, to be renamed onto it with ``os.replace``.

    Raises ``InputError`` when the folder does not exist or is not writable.
    """
    final = Path(final)
    folder = final.parent if str(final.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"output folder {str(folder)!r} does not exist")
    if not os.access(folder, os.W_OK):
        raise InputError(f"output folder {str(folder)!r} is not writable")
    return folder / f".{final.name}.{os.getpid()}.tmp"


def write_json(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as JSON (indent 1, a final newline) to ``path`` atomically: a temporary name in the same
    folder, then ``os.replace``; the temporary file is removed when writing fails."""
    import json

    tmp = atomic_path(path)
    try:
        tmp.write_text(json.dumps(obj, indent=1) + "\n")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _first_existing(folder: Path) -> Path:
    p = folder
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_output_parent(path: str | os.PathLike) -> None:
    """``InputError`` unless the parent folder of ``path`` exists or can be created: no side effect.

    The nearest existing ancestor must be a writable folder (not a file)."""
    folder = Path(path).parent if str(Path(path).parent) else Path(".")
    if folder.is_dir():
        if not os.access(folder, os.W_OK):
            raise InputError(f"output folder {str(folder)!r} is not writable")
        return
    base = _first_existing(folder)
    if not base.is_dir():
        raise InputError(f"cannot create output folder {str(folder)!r}: {str(base)!r} is a file")
    if not os.access(base, os.W_OK):
        raise InputError(f"cannot create output folder {str(folder)!r}: {str(base)!r} is not writable")


def make_parents(path: str | os.PathLike) -> list[Path]:
    """Create the missing parent folders of ``path``; returns those created (outermost first).

    ``InputError`` (one line) when a folder cannot be created."""
    check_output_parent(path)
    folder = Path(path).parent if str(Path(path).parent) else Path(".")
    missing = []
    p = folder
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder {str(folder)!r}: {exc.strerror or exc}") from None
    return missing[::-1]


def lock_path(path: str | os.PathLike) -> Path:
    """The lock file of output ``path``: ``.<name>.lock`` in the same folder."""
    p = Path(path)
    return p.with_name(f".{p.name}.lock")


class _Lock:
    """An exclusive, non-blocking ``flock`` on a lock file that is removed on release."""

    def __init__(self, target: Path):
        self.target, self.path, self.fd = target, lock_path(target), None

    def acquire(self) -> None:
        import fcntl

        while True:  # the file may be unlinked by its releasing owner between our open and our flock
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except OSError as exc:
                raise InputError(f"output folder {str(self.path.parent)!r} is not writable "
                                 f"({exc.strerror})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise InputError(f"{str(self.target)!r} is being written by another process (pid {owner}, lock "
                                 f"{self.path.name}); wait for it to finish or pick another output") from None
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            os.unlink(self.path)  # while still holding the lock, so no one else holds this inode
        except OSError:
            pass
        os.close(self.fd)
        self.fd = None


@contextmanager
def claim_output(path: str | os.PathLike, lock: bool = True) -> Iterator[Path]:
    """Create the missing parents of ``path`` and hold its lock for the block (see the module docstring).

    On an exception the folders this call created are removed again when they are still empty."""
    target = Path(path)
    created = make_parents(target)
    held = _Lock(target) if lock else None
    ok = False
    try:
        if held is not None:
            held.acquire()
        yield target
        ok = True
    finally:
        if held is not None:
            held.release()
        if not ok:
            for folder in reversed(created):
                try:
                    folder.rmdir()
                except OSError:
                    break


def check_finite(name: str, array, where: str = "") -> None:
    """``NonFiniteOutput`` when ``array`` holds NaN or Inf (called before the rename onto an output)."""
    a = np.asarray(array)
    if a.dtype.kind in "fc" and not np.isfinite(a).all():
        bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise NonFiniteOutput(f"{where}{': ' if where else ''}{name} holds {bad} NaN or Inf value(s); "
                              f"nothing was written")


_MESSAGES = {errno.ENOSPC: ("no space left", "os error 28", f"errno = {errno.ENOSPC},"),
             errno.EFBIG: ("file too large", "os error 27", f"errno = {errno.EFBIG},"),
             errno.EDQUOT: ("quota exceeded", "os error 122", f"errno = {errno.EDQUOT},")}


def write_failure(exc: BaseException, path: str | os.PathLike, need: int = 0, note: str = "") -> BaseException:
    """The error to raise after writing ``path`` failed with ``exc``.

    An ``OSError`` with an errno is kept (with ``path`` as its filename when it had none). Otherwise, when the
    message, the free space (less than ``need`` bytes) or the file-size limit (``ulimit -f``) says the disk
    refused the write, ``OSError(ENOSPC | EFBIG)`` naming ``path``; anything else is returned unchanged."""
    path = str(path)
    suffix = f"; {note}" if note else ""
    if isinstance(exc, OSError) and exc.errno is not None:  # name the user's path, not a temporary one
        return OSError(exc.errno, f"{os.strerror(exc.errno)}{suffix}", path)
    text = str(exc).lower()
    code = next((e for e, keys in _MESSAGES.items() if any(k in text for k in keys)), None)
    if code is None:
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if limit != resource.RLIM_INFINITY:  # torch.save says only "failed writing file"
            code = errno.EFBIG
    if code is None and need:
        try:
            if shutil.disk_usage(Path(path).parent if Path(path).parent.exists() else ".").free < need:
                code = errno.ENOSPC
        except OSError:
            pass
    if code is None:
        return exc
    return OSError(code, f"{os.strerror(code)}{suffix}", path)


class FailSafeFile(io.RawIOBase):
    """A file for h5py's ``fileobj`` driver that never lets HDF5 see a failed write.

    HDF5 cannot survive a write that fails (a full disk, ``ulimit -f``): it prints a traceback per open
    object and crashes when the file is closed or at exit (h5py issue 914). This file records the first
    ``OSError`` of a write or truncate in ``failed`` and from then on drops writes (the file is being
    thrown away), so the writer can check ``failed``, close the file normally, delete it and say one line.

        raw = FailSafeFile(tmp)
        with h5py.File(raw, "w") as f:
            ...
        raw.close()
        if raw.failed: raise write_failure(raw.failed, out)
    """

    def __init__(self, path: str | os.PathLike):
        super().__init__()
        self.path = Path(path)
        self._f = open(self.path, "w+b", buffering=0)
        self.failed: OSError | None = None

    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._f.seek(offset, whence)

    def tell(self) -> int:
        return self._f.tell()

    def readinto(self, b) -> int:
        return self._f.readinto(b)

    def write(self, b) -> int:
        n = len(memoryview(b).cast("B"))
        if self.failed is None:
            try:
                return self._f.write(b)
            except OSError as exc:
                self.failed = exc
        self._f.seek(n, os.SEEK_CUR)
        return n

    def truncate(self, size: int | None = None) -> int:
        if self.failed is None:
            try:
                return self._f.truncate(size)
            except OSError as exc:
                self.failed = exc
        return self._f.tell() if size is None else size

    def flush(self) -> None:
        return None

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()
        super().close()
