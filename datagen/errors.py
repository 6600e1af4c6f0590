"""The two exceptions every command line turns into one line on stderr (``datagen.cli_errors``).

- ``InputError``: bad user input, a ``ValueError``; exit code 2.
- ``Interrupted``: a signal (SIGINT, SIGTERM) stopped the work after it saved what it could; exit 128 + signal.
"""

from __future__ import annotations

__all__ = ["InputError", "Interrupted"]


class InputError(ValueError):
    """Bad user input: the CLI prints the message as one line and exits with code 2."""


class Interrupted(Exception):
    """A signal (SIGINT, SIGTERM) stopped the work after it saved what it could; the CLI prints the message
    as one line and exits with 128 + ``signum`` (130 for SIGINT, 143 for SIGTERM)."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = int(signum)
