"""What every artefact records about where it came from: package versions, the git commit, and the
attribute set (seed, config, versions, commit) that HDF5 files and results JSON carry (STYLE rule 7).

    from datagen.provenance import provenance
    attrs = provenance(seed=0, config=asdict(cfg))   # {"config": json, "versions": json, "seed": 0, "git_commit": ...}

``git_dirty`` (only when the source tree has uncommitted edits to tracked Python files) names those files, so a
result made from code that no commit holds is not mistaken for that commit's.
"""

from __future__ import annotations

import json
import subprocess
from importlib import metadata
from pathlib import Path

__all__ = ["package_versions", "git_commit", "git_dirty", "source_state", "provenance"]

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


def _git(*args: str) -> str | None:
    """stdout of ``git args`` run in this package's folder, or None when git is missing or fails."""
    try:
        res = subprocess.run(["git", *args], cwd=Path(__file__).resolve().parent, capture_output=True, text=True,
                             timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return res.stdout if res.returncode == 0 else None


def git_commit() -> str | None:
    """The commit of the source tree this code runs from, or None when unknown."""
    return (_git("rev-parse", "HEAD") or "").strip() or None


def git_dirty() -> str:
    """The tracked Python files of the source tree that differ from its commit, space-separated ("" when clean
    or unknown): an artefact made from uncommitted code says so beside ``git_commit``."""
    out = _git("status", "--porcelain", "--untracked-files=no", "--", ":/*.py") or ""  # ":/": from the top
    return " ".join(sorted(line[3:].strip() for line in out.splitlines() if line.strip()))


def source_state() -> dict[str, str | None]:
    """``{"git_commit": ...}``, plus ``"git_dirty"`` (``git_dirty()``) when tracked Python files were modified."""
    dirty = git_dirty()
    return {"git_commit": git_commit(), **({"git_dirty": dirty} if dirty else {})}


def provenance(seed: int | None, config: dict) -> dict[str, str | int]:
    """Attributes every artefact carries: seed, config (JSON), versions (JSON), git commit when known."""
    out: dict[str, str | int] = {
        "config": json.dumps(config, sort_keys=True),
        "versions": json.dumps(package_versions(), sort_keys=True),
    }
    if seed is not None:
        out["seed"] = int(seed)
    out.update({k: v for k, v in source_state().items() if v})  # git_commit when known, git_dirty when dirty
    return out
