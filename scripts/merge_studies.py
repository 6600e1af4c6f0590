"""Put the columns of other ``eval study`` JSONs beside a study's, on the same held-out episodes.

    python scripts/merge_studies.py data/results/study_gain8_v.json runs/reg_gain8_test.json \
        --out data/results/study_gain8_v.json

Each PART must be a complete study of the same split, plants, episodes, T, scenarios and training seeds as
BASE, and its oracle must score the same on every scenario (the same episodes; checked to 1e-12). Its controller
column (a part must have no baselines: ``--baselines ''``) is added after BASE's own and before its baselines; its config, models, commit and
CPU time are recorded under ``parts``; ``cpu_seconds`` and ``seconds`` become the sums. Written atomically; a
column name already in BASE is refused (exit 2), so a rerun on its own output must not add the same part twice.

A PART written ``FILE:COLUMN`` is one column of an earlier study (its own DDPM column, or a column that was itself
merged into it), with that study's oracle, config and models for that column; the rest of FILE is not used, and
its cost stays FILE's (recorded under ``parts``, not added to the sums):

    python scripts/merge_studies.py runs/lead_gain8_test.json data/results/study_gain8_cell.json:ddpm-cell \
        data/results/study_gain8_cell.json:regression-mlp --out data/results/study_gain8_cell_lead.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

_SAME = ("split", "n_plants", "episodes", "T", "scenarios", "training_seeds", "plant_seed", "episode_seed")


def column(doc: dict, name: str, source: str = "") -> dict:
    """The part of ``doc`` that is its column ``name`` and the oracle, as a study of its own (``FILE:COLUMN``)."""
    from datagen.errors import InputError

    if name not in next(iter(doc["cells"].values())) or name == "oracle":
        raise InputError(f"{source or 'the study'} has no controller column {name!r}")
    own = name == doc["config"]["name"]
    src = doc if own else (doc.get("parts") or {}).get(name)
    if src is None:
        raise InputError(f"{source or 'the study'}: column {name!r} is a baseline, not a model column")
    part = {"kind": "study", "complete": doc.get("complete"), "protocol": doc["protocol"],
            "config": src["config"], "models": src["models"], "git_commit": src["git_commit"],
            "cpu_seconds": src["cpu_seconds"], "recipe_choice": src.get("recipe_choice"), "taken_from": source,
            "cells": {sc: {name: row[name], "oracle": row["oracle"]} for sc, row in doc["cells"].items()}}
    return part


def merge(base: dict, parts: list[dict]) -> dict:
    from student_large import _merge

    from datagen.errors import InputError

    doc = json.loads(json.dumps(base))
    doc.setdefault("parts", {})
    for part in parts:
        if not part.get("complete"):
            raise InputError(f"part {part['config']['name']!r} is not a complete study")
        bad = [k for k in _SAME if part["protocol"].get(k) != base["protocol"].get(k)]
        if bad:
            raise InputError(f"part {part['config']['name']!r}: {bad[0]} {part['protocol'].get(bad[0])!r} differs "
                             f"from the base's {base['protocol'].get(bad[0])!r}")
        name = part["config"]["name"]
        extra = [k for k in next(iter(part["cells"].values())) if k not in (name, "oracle")]
        if extra:
            raise InputError(f"part {name!r} has baseline columns ({', '.join(extra)}); run it with --baselines ''")
        if name in next(iter(doc["cells"].values())):
            raise InputError(f"column {name!r} is already in the base study")
        try:
            _merge(doc, part)
        except RuntimeError as exc:
            raise InputError(str(exc)) from None
        lead = [base["config"]["name"], *doc["parts"], name]
        for sc, row in doc["cells"].items():  # base DDPM, the parts in order, then the base's baselines, oracle
            doc["cells"][sc] = {k: row[k] for k in [*lead, *(k for k in row if k not in lead and k != "oracle"),
                                                   "oracle"]}
        doc["parts"][name] = {"config": part["config"], "models": part["models"], "git_commit": part["git_commit"],
                              "cpu_seconds": part["cpu_seconds"], "recipe_choice": part.get("recipe_choice"),
                              **({"taken_from": part["taken_from"]} if part.get("taken_from") else {})}
        if not part.get("taken_from"):  # a column of an earlier study was paid for there
            doc["cpu_seconds"] = doc.get("cpu_seconds", 0) + part["cpu_seconds"]
            doc["seconds"] = doc.get("seconds", 0) + part["seconds"]
    return doc


def main(argv=None) -> int:
    from datagen.cli_errors import run_cli

    def _main(argv):
        p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
        p.add_argument("base", type=Path)
        p.add_argument("parts", nargs="+", help="study JSONs, or FILE:COLUMN for one column of a study")
        p.add_argument("--out", type=Path, required=True)
        a = p.parse_args(argv)
        from datagen.outputs import write_json

        load = lambda f: json.loads(Path(f).read_text())  # noqa: E731

        def part(arg: str) -> dict:
            path, _, name = arg.rpartition(":")
            if not path or Path(arg).is_file():
                return load(arg)
            return column(load(path), name, path)

        doc = merge(load(a.base), [part(f) for f in a.parts])
        write_json(a.out, doc)
        print(f"wrote {a.out}")
        return 0

    return run_cli(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
