"""Plant fingerprints: which plants a dataset holds, so evaluation can refuse the plants a model trained on.

A plant's hash is the SHA-256 of its cell matrices and its coupling in the COO layout of DESIGN §3
(``cell_A, cell_B, cell_C, cell_D, W_row, W_col, W_val``), each as float64 / int64 with its shape. The same
plant gives the same hash whether it is a ``Plant`` in memory or a ``plants/<p>`` group of a dataset file.

    from datagen.fingerprint import plant_hash, dataset_fingerprint
    plant_hash(plant)                 # 'sha256:9f…'
    dataset_fingerprint("data/x.h5")  # {"seed", "topology", "family", "N", "plant_hashes": [...]}
"""

from __future__ import annotations

import hashlib

import numpy as np

__all__ = ["plant_hash", "plant_hash_from_arrays", "dataset_fingerprint", "overlap"]

_FIELDS = ("cell_A", "cell_B", "cell_C", "cell_D", "W_row", "W_col", "W_val")


def plant_hash_from_arrays(arrays: dict) -> str:
    """Hash of the DESIGN §3 plant arrays (``cell_A`` … ``W_val``)."""
    h = hashlib.sha256()
    for name in _FIELDS:
        a = np.asarray(arrays[name])
        a = np.ascontiguousarray(a, dtype=np.int64 if name in ("W_row", "W_col") else np.float64)
        h.update(f"{name}{a.shape}".encode())
        h.update(a.tobytes())
    return "sha256:" + h.hexdigest()


def plant_hash(plant) -> str:
    """Hash of a ``datagen.Plant`` (equal to the hash of the group ``write_plant`` stores it as)."""
    W = plant.W.tocoo()
    return plant_hash_from_arrays({"cell_A": plant.cell_A, "cell_B": plant.cell_B, "cell_C": plant.cell_C,
                                   "cell_D": plant.cell_D, "W_row": W.row, "W_col": W.col, "W_val": W.data})


def dataset_fingerprint(path) -> dict:
    """Generation seed, topology, family, grid and the hash of each plant of a dataset file.

    Files without a ``plants/`` group (hand-made test files) give an empty ``plant_hashes``.
    """
    import h5py

    with h5py.File(path, "r") as f:
        attrs = f.attrs
        seed = attrs.get("seed")
        out = {
            "seed": int(seed) if seed is not None else None,
            "topology": str(attrs.get("topology", "")) or None,
            "family": str(attrs.get("family", "")) or None,
            "N": int(attrs["N"]) if "N" in attrs else None,
            "plant_hashes": [],
        }
        if "plants" in f:
            groups = sorted(f["plants"], key=lambda k: int(k) if str(k).isdigit() else str(k))
            out["plant_hashes"] = [plant_hash_from_arrays({n: f["plants"][g][n][()] for n in _FIELDS})
                                   for g in groups]
    return out


def overlap(hashes_a, hashes_b) -> list[int]:
    """Positions in ``hashes_a`` whose hash is also in ``hashes_b``."""
    b = set(hashes_b or ())
    return [i for i, h in enumerate(hashes_a or ()) if h in b]
