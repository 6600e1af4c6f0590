"""Plant fingerprints: which plants a dataset holds, so evaluation can refuse the plants a model trained on.

A plant's hash is the SHA-256 of its cell matrices and its coupling in the COO layout of DESIGN §3
(``cell_A, cell_B, cell_C, cell_D, W_row, W_col, W_val``), each with its shape: the indices as int64, the values
rounded to float32 (``sha256f32:``, the default). The same plant gives the same hash whether it is a ``Plant`` in
memory or a ``plants/<p>`` group of a dataset file.

Why float32: the cell matrices come out of ``scipy`` (``expm`` in ``control.c2d``), whose last bits depend on the
machine's BLAS kernels. The same seeds drew plants whose float64 bytes differed between two machines of this
project, so a float64 hash (``sha256:``, what runs and studies recorded before) made on one machine does not match
the same plant hashed on another, and the held-out guard would miss a training plant. Rounded to float32, values a
few float64 ulps apart hash alike except where they straddle a float32 rounding point (about one value in 10^8 per
ulp of difference), while two different draws differ far beyond float32 precision. ``overlap_plants`` compares
plants with recorded hashes of either kind, so older run.json files are still checked (as exactly as before).

    from datagen.fingerprint import plant_hash, dataset_fingerprint
    plant_hash(plant)                 # 'sha256f32:9f…'
    dataset_fingerprint("data/x.h5")  # {"seed", "topology", "family", "N", "plant_hashes": [...]}
"""

from __future__ import annotations

import hashlib

import numpy as np

__all__ = ["plant_hash", "plant_hash_from_arrays", "dataset_fingerprint", "overlap", "overlap_plants", "hash_kind",
           "HASH_KINDS"]

_FIELDS = ("cell_A", "cell_B", "cell_C", "cell_D", "W_row", "W_col", "W_val")


HASH_KINDS = {"f32": "sha256f32:", "f64": "sha256:"}
"""Hash kind -> prefix: ``f32`` (values rounded to float32; the default) and ``f64`` (exact float64 bytes: older
files)."""


def hash_kind(h: str) -> str:
    """The kind (``HASH_KINDS`` key) of a recorded plant hash, from its prefix (no prefix is another's prefix)."""
    for kind, prefix in HASH_KINDS.items():
        if str(h).startswith(prefix):
            return kind
    raise ValueError(f"not a plant hash: {h!r}")


def plant_hash_from_arrays(arrays: dict, kind: str = "f32") -> str:
    """Hash of the DESIGN §3 plant arrays (``cell_A`` … ``W_val``), of ``kind`` (``HASH_KINDS``)."""
    if kind not in HASH_KINDS:
        raise ValueError(f"unknown plant hash kind {kind!r}; choose from {', '.join(HASH_KINDS)}")
    real = np.float32 if kind == "f32" else np.float64
    h = hashlib.sha256()
    for name in _FIELDS:
        a = np.asarray(arrays[name])
        a = np.ascontiguousarray(a, dtype=np.int64 if name in ("W_row", "W_col") else real)
        h.update(f"{name}{a.shape}".encode())
        h.update(a.tobytes())
    return HASH_KINDS[kind] + h.hexdigest()


def _plant_arrays(plant) -> dict:
    W = plant.W.tocoo()
    return {"cell_A": plant.cell_A, "cell_B": plant.cell_B, "cell_C": plant.cell_C, "cell_D": plant.cell_D,
            "W_row": W.row, "W_col": W.col, "W_val": W.data}


def plant_hash(plant, kind: str = "f32") -> str:
    """Hash of a ``datagen.Plant`` (equal to the hash of the group ``write_plant`` stores it as)."""
    return plant_hash_from_arrays(_plant_arrays(plant), kind)


def dataset_fingerprint(path, against=None) -> dict:
    """Generation seed, topology, family, grid and the hash of each plant of a dataset file.

    With ``against`` (recorded training-plant hashes, of either kind) it also gives ``overlap``: the positions of
    the file's plants that are among them (``overlap_plants``), from the same read of the file.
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
        arrays = []
        if "plants" in f:
            groups = sorted(f["plants"], key=lambda k: int(k) if str(k).isdigit() else str(k))
            arrays = [{n: f["plants"][g][n][()] for n in _FIELDS} for g in groups]
            out["plant_hashes"] = [plant_hash_from_arrays(a) for a in arrays]
        if against is not None:
            out["overlap"] = _overlap_arrays(arrays, against)
    return out


def overlap(hashes_a, hashes_b) -> list[int]:
    """Positions in ``hashes_a`` whose hash is also in ``hashes_b``."""
    b = set(hashes_b or ())
    return [i for i, h in enumerate(hashes_a or ()) if h in b]


def _overlap_arrays(arrays, hashes) -> list[int]:
    """Positions in ``arrays`` (plant array dicts) whose hash, of any kind ``hashes`` holds, is in ``hashes``."""
    b = set(hashes or ())
    kinds = tuple(dict.fromkeys(hash_kind(h) for h in b))
    return [i for i, a in enumerate(arrays) if any(plant_hash_from_arrays(a, k) in b for k in kinds)]


def overlap_plants(plants, hashes) -> list[int]:
    """Positions of ``plants`` whose hash, of any kind that ``hashes`` (recorded training plants) holds, is in it."""
    return _overlap_arrays([_plant_arrays(p) for p in plants], hashes)
