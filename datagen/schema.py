"""Conventions shared by every stage: channel order, dataset schema, provenance, input errors.

DESIGN §2-§3. Each convention is defined here once; other modules import it.

- ``CHANNELS``: the five window channels, in order, ``s_{t-1}, a_{t-1}, s_t, a_t, s_{t+1}``.
- ``SCHEMA_VERSION``: the HDF5 dataset schema this code writes by default (2: a root over shard files);
  ``SINGLE_FILE_SCHEMA`` (1) is the one-file layout of ``--single-file``; readers accept ``SCHEMA_VERSIONS``.
- ``InputError``: a ``ValueError`` that the command lines turn into one line on stderr and exit code 2.
"""

from __future__ import annotations

import json
import os
import subprocess
from importlib import metadata
from pathlib import Path

__all__ = [
    "CHANNELS",
    "CHANNEL_INDEX",
    "SCHEMA_VERSION",
    "SINGLE_FILE_SCHEMA",
    "SCHEMA_VERSIONS",
    "InputError",
    "parse_channels",
    "package_versions",
    "git_commit",
    "provenance",
    "atomic_path",
]

CHANNELS: tuple[str, ...] = ("s_prev", "a_prev", "s", "a", "s_next")
"""Window channels in order: s_{t-1}, a_{t-1}, s_t, a_t, s_{t+1} (DESIGN §2)."""

CHANNEL_INDEX: dict[str, int] = {name: i for i, name in enumerate(CHANNELS)}

SCHEMA_VERSION: int = 2
"""Version of the HDF5 dataset layout written by default: a root over shard files (DESIGN §3, datagen.layout)."""

SINGLE_FILE_SCHEMA: int = 1
"""Version of the one-file layout of DESIGN §3 (``python -m datagen --single-file``)."""

SCHEMA_VERSIONS: tuple[int, ...] = (SINGLE_FILE_SCHEMA, SCHEMA_VERSION)
"""Schema versions the readers accept."""


class InputError(ValueError):
    """Bad user input: the CLI prints the message as one line and exits with code 2."""


def parse_channels(spec: str | list[str] | tuple[str, ...] | None) -> tuple[str, ...]:
    """Parse a channel list such as ``"s_prev,a_prev,s,s_next"``; ``"none"`` or ``""`` gives ``()``.

    Returns the names in ``CHANNELS`` order. Raises ``InputError`` naming an unknown channel.
    """
    if spec is None:
        return ()
    names = [c.strip() for c in spec.split(",")] if isinstance(spec, str) else list(spec)
    names = [c for c in names if c and c != "none"]
    unknown = [c for c in names if c not in CHANNEL_INDEX]
    if unknown:
        raise InputError(f"unknown channel {unknown[0]!r}; channels are {','.join(CHANNELS)}")
    return tuple(c for c in CHANNELS if c in names)


_PACKAGES = ("numpy", "scipy", "control", "h5py", "torch", "diffusers", "accelerate", "setpoint-diffusion")


def package_versions() -> dict[str, str]:
    """Versions of the packages that shape an artefact (missing ones are left out)."""
    out = {}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def git_commit() -> str | None:
    """The commit of the source tree this code runs from, or None when unknown."""
    try:
        res = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return res.stdout.strip() or None if res.returncode == 0 else None


def provenance(seed: int | None, config: dict) -> dict[str, str | int]:
    """Attributes every artefact carries: seed, config (JSON), versions (JSON), git commit when known."""
    out: dict[str, str | int] = {
        "config": json.dumps(config, sort_keys=True),
        "versions": json.dumps(package_versions(), sort_keys=True),
    }
    if seed is not None:
        out["seed"] = int(seed)
    commit = git_commit()
    if commit:
        out["git_commit"] = commit
    return out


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
