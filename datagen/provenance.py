"""What every artefact records about where it came from: package versions, the git commit, and the
attribute set (seed, config, versions, commit) that HDF5 files and results JSON carry (STYLE rule 7).

    from datagen.provenance import provenance
    attrs = provenance(seed=0, config=asdict(cfg))   # {"config": json, "versions": json, "seed": 0, "git_commit": ...}
"""

from __future__ import annotations

import json
import subprocess
from importlib import metadata
from pathlib import Path

__all__ = ["package_versions", "git_commit", "provenance"]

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
