"""The data conventions shared by every stage: channel order and the dataset schema versions (DESIGN §2-§3).

Each is defined here once; other modules import it. Input errors live in ``datagen.errors``, provenance
(versions, git commit) in ``datagen.provenance``, atomic output paths in ``datagen.outputs``.

- ``CHANNELS``: the five window channels, in order, ``s_{t-1}, a_{t-1}, s_t, a_t, s_{t+1}``.
- ``SCHEMA_VERSION``: the HDF5 dataset schema this code writes by default (2: a root over shard files);
  ``SINGLE_FILE_SCHEMA`` (1) is the one-file layout of ``--single-file``; readers accept ``SCHEMA_VERSIONS``.
- ``parse_channels``: a ``--known`` style channel list, validated, in ``CHANNELS`` order.
"""

from __future__ import annotations

from .errors import InputError

__all__ = [
    "CHANNELS",
    "CHANNEL_INDEX",
    "SCHEMA_VERSION",
    "SINGLE_FILE_SCHEMA",
    "SCHEMA_VERSIONS",
    "parse_channels",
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
