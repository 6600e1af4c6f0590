"""``python -m eval render``: the README's tables, rendered from committed JSON, never typed (issue 11).

    python -m eval render            # rewrite every rendered block of README.md
    python -m eval render --check    # exit 1 (and name the sections) when README.md differs from its render

A rendered block in README.md is delimited by two HTML comments on their own lines::

    <!-- BEGIN rendered:<section> -->
    ...generated markdown...
    <!-- END rendered:<section> -->

``REGISTRY`` maps each section to ``(json paths, "module:function")``: the JSON files (relative to the
repository root) and a pure function ``render_<section>(data) -> str`` that turns them into markdown (a table
and one-line readings computed from the data). With one path ``data`` is that file's content; with several
it is ``{path: content}``. Every section of the registry must appear exactly once in README.md, and every
block in README.md must be in the registry.
"""

from __future__ import annotations

import difflib
import importlib
import json
import os
import re
import sys
from pathlib import Path

from datagen.errors import InputError

__all__ = ["REGISTRY", "ROOT", "render_section", "render_text", "render_file"]

ROOT = Path(__file__).resolve().parent.parent
"""Repository root: README.md and the JSON paths of ``REGISTRY`` are relative to it."""

CELL_RESULTS = {
    **{k: f"study_{v}_cell" for k, v in {
        "gain8": "gain8", "fo8": "fo8", "N32": "gain32", "fo32": "fo32", "so8": "so8", "so32": "so32",
        "diffusion-gain8": "diffusion_gain8", "diffusion-gain32": "diffusion_gain32",
        "diffusion-fo8": "diffusion_first-order8", "diffusion-fo32": "diffusion_first-order32",
        "random-gain8": "random_gain8", "random-gain32": "random_gain32",
        "random-fo8": "random_first-order8", "random-fo32": "random_first-order32"}.items()},
    # recipes chosen on validation after the cell recipe (coupled first-order grids)
    "diffusion-fo8-nbr": "study_diffusion_first-order8_cellnbr", "diffusion-fo32-nbr": "study_diffusion_first-order32_cellnbr",
    "random-fo8-6000": "study_random_first-order8_cell6000", "random-fo32-6000": "study_random_first-order32_cell6000",
    # the setpoint lead chosen on validation, on the same models as the recipe before it
    **{f"{k}-lead": f"{v}_lead" for k, v in {
        "gain8": "study_gain8_cell", "N32": "study_gain32_cell",
        "diffusion-gain8": "study_diffusion_gain8_cell", "diffusion-gain32": "study_diffusion_gain32_cell",
        "random-gain8": "study_random_gain8_cell", "random-gain32": "study_random_gain32_cell",
        "diffusion-fo8-nbr": "study_diffusion_first-order8_cellnbr",
        "diffusion-fo32-nbr": "study_diffusion_first-order32_cellnbr"}.items()},
    # the N = 32 lead row again with the protocol's 16 episodes in every scenario (the 4-episode file stays)
    "N32-lead16": "study_gain32_cell_lead16",
    # the N = 32 second-order row again with the protocol's 16 episodes (the 4-episode file stays)
    "so32-16": "study_so32_cell16",
    # the N = 32 first-order row again with the protocol's 16 episodes (the 4-episode file stays)
    "fo32-16": "study_fo32_cell16",
    # the N = 32 diffusion gain lead row again with the protocol's 16 episodes (the 4-episode file stays)
    "diffusion-gain32-lead16": "study_diffusion_gain32_cell_lead16",
    # the N = 32 random first-order row again with the protocol's 16 episodes (the 4-episode file stays)
    "random-fo32-6000-16": "study_random_first-order32_cell6000_16",
    # the N = 32 random gain lead row again with the protocol's 16 episodes (the 4-episode file stays)
    "random-gain32-lead16": "study_random_gain32_cell_lead16",
    # the N = 32 diffusion first-order lead row again with the protocol's 16 episodes (the 4-episode file stays)
    "diffusion-fo32-nbr-lead16": "study_diffusion_first-order32_cellnbr_lead16",
    # the N = 8 first-order models with the median of 5 samples, chosen on validation after the one-sample test
    "fo8-k5": "study_fo8_cell_k5",
    # the chosen first-order recipes trained also on the opening windows (--opening), chosen on validation
    "fo8-k5-open": "study_fo8_cell_k5_open",
    "diffusion-fo8-nbr-lead-open": "study_diffusion_first-order8_cellnbr_lead_open",
    "diffusion-fo32-nbr-lead-open16": "study_diffusion_first-order32_cellnbr_lead_open16",
    # the diffusion first-order --opening models sampled deterministically (--init-noise 0.0), chosen on validation
    "diffusion-fo8-nbr-lead-open-init0": "study_diffusion_first-order8_cellnbr_lead_open_init0",
    "diffusion-fo32-nbr-lead-open-init0-16": "study_diffusion_first-order32_cellnbr_lead_open_init0_16",
    "fo32-open16": "study_fo32_cell_open16",
    # the diffusion first-order recipe with quiet training runs and --still-approach 0.85, chosen on validation2
    "diffusion-fo8-nbr-lead-open-init0-noisewide-still": "study_diffusion_first-order8_cellnbr_lead_open_init0_noisewide_still",
    "diffusion-fo32-nbr-lead-open-init0-noisewide-still-16":
        "study_diffusion_first-order32_cellnbr_lead_open_init0_noisewide_still_16",
    # the N = 32 gain rows with a setpoint lead and deterministic DDIM chosen at N = 32 on validation
    "N32-lead0.75-init0-16": "study_gain32_cell_lead0.75-init0_16",
    "diffusion-gain32-lead0.625-init0-16": "study_diffusion_gain32_cell_lead0.625-init0_16",
    # the diffusion N = 32 gain row with --first-approach 1.5, chosen on validation2
    "diffusion-gain32-lead0.625-init0-first1.5-16": "study_diffusion_gain32_cell_lead0.625-init0-first1.5_16",
    # the same row trained on files of per-cell setpoints (--data-scenario per-cell), chosen on validation3
    "diffusion-gain32-data-per-cell-16": "study_diffusion_gain32_cell_data-per-cell_lead0.625-init0-first1.5_16",
    # then the neighbour-mean denoiser on those files with --still-approach 0.85, chosen on validation4
    "diffusion-gain32-nbr-data-per-cell-still-16":
        "study_diffusion_gain32_cellnbr_data-per-cell_lead0.625-init0-first1.5-still0.85_16",
}
"""README section ``results-cell-<key>`` -> the test study ``data/results/<value>.json`` it renders."""

GRID_ROWS = ("gain8-lead", "fo8-k5-open", "N32-lead0.75-init0-16", "fo32-open16", "so8", "so32-16", "diffusion-gain8-lead",
             "diffusion-gain32-nbr-data-per-cell-still-16",
             "diffusion-fo8-nbr-lead-open-init0-noisewide-still",
             "diffusion-fo32-nbr-lead-open-init0-noisewide-still-16", "random-gain8-lead", "random-gain32-lead16", "random-fo8-6000",
             "random-fo32-6000-16")
"""The ``CELL_RESULTS`` studies of the README's issue-12 grid, one row each: per row the recipe chosen last."""


_INIT0 = ("2-6000", "-init0")
NRMSE_SWEEPS = {
    "": (("2-6000", ""), ("2-6000", "-k5"), _INIT0, ("4-6000", ""), ("2-12000", "")),
    "_lr": (_INIT0, ("2-6000", "-init0-cos"), ("2-6000", "-init0-lr3e-4")),
    "_cautious": (_INIT0, ("2-6000", "-k8"), ("2-6000", "-k8-cautious")),
    "_noise": (_INIT0, ("2-6000", "-init0-noise0.1"), ("2-6000", "-init0-noise0.03")),
    "_noiselow": (_INIT0, ("2-6000", "-init0-noiselow0.0"), ("2-6000", "-init0-noiselow0.1")),
    "_noisewide": (_INIT0, ("2-6000", "-init0-noise0.5-low0.1"), ("2-6000", "-init0-noise0.6-low0.0")),
}
"""The declared NRMSE sweeps on the diffusion first-order --opening recipe (README blocks
``recipe_validation_diffusion_fo_nrmse<key>``): per row (history-steps, suffix) of its validation file, the base first."""

PID_SWEEP = ("0.5", "0.5-init0", "0.625", "0.625-init0", "0.75", "0.75-init0")
"""The declared sweep of the N = 32 `gain` rows against PID (README blocks ``recipe_validation_gain32_pid_<topology>``;
the rule: ``eval.recipe_sweep.render_pid_sweep``): setpoint lead and starting noise of each validation file, the base first."""

TARGET_SWEEP_V2 = ("", "-noise0.6-low0.0", "-still0.85", "-still0.7", "-noise0.6-low0.0-still0.85",
                   "-noise0.6-low0.0-still0.7")
"""The declared sweep on the fresh ``validation2`` split for the diffusion first-order rows (README block
``recipe_validation2_diffusion_fo``; the rule: ``eval.recipe_sweep.render_target_sweep``): each file's suffix, the
base first."""

REGISTRY: dict[str, tuple[tuple[str, ...], str]] = {
    "results-student": (("data/results/study_gain8_student.json",), "eval.study_report:render_results"),
    "results-student-N32": (("data/results/study_gain32_student.json",), "eval.results_large:render_results_large"),
    "issue12_fastdiag_validation": (("data/results/issue12_fastdiag_validation.json",), "eval.results_large:render_fastdiag"),
    "results": (("data/results/study_gain8_k1.json",), "eval.study_report:render_results"),
    **{f"results-cell-{k}": ((f"data/results/{v}.json",), "eval.results_large:render_results_large")
       for k, v in CELL_RESULTS.items()},
    "results-cell-N32-lead-fast16": (("data/results/study_gain32_cell_lead_fast16.json",),
                                     "eval.results_large:render_results_large"),
    "issue12_grid": (tuple(f"data/results/{CELL_RESULTS[k]}.json" for k in GRID_ROWS),
                     "eval.results_grid:render_results_grid"),
    "results-v-gain8": (("data/results/study_gain8_v.json",), "eval.results_large:render_results_large"),
    "results-v-fo8": (("data/results/study_fo8_v.json",), "eval.results_large:render_results_large"),
    "student_requests_validation": (tuple(f"data/results/student_validation/gain8_{v}_validation.json"
                                          for v in ("student", "student-req0.5")), "eval.recipe_sweep:render_recipe_sweep"),
    "student_cell_validation": (tuple(f"data/results/student_validation/gain8_cell_{v}_validation.json"
                                      for v in ("students", "students_req0.5")), "eval.recipe_sweep:render_recipe_sweep"),
    "results-v-student-N32": (("data/results/study_gain32_v_student.json",),
                              "eval.results_large:render_results_large"),
    "reference-N16": (("data/eval_reference_N16.json",), "eval.tables:render_reference"),
    "reference-N8": (("data/eval_reference_N8.json",), "eval.tables:render_reference"),
    "performance": (("data/bench/bench_full.json",), "eval.bench:render_performance"),
    "datagen_scale": (("data/bench/datagen_scale.json",), "datagen.bench_render:render_datagen_scale"),
    "datagen_ceiling": (("data/bench/datagen_ceiling.json",), "datagen.bench_render:render_datagen_ceiling"),
    "random_family": (("data/results/random_family.json",), "eval.random_family:render_random_family"),
    "random_family_cell": (("data/results/random_family_cell.json",), "eval.random_family:render_random_family"),
    "random_family_cell_h4": (("data/results/random_family_cell_h4.json",), "eval.random_family:render_random_family"),
    "random_family_cell_h4_18000": (("data/results/random_family_cell_h4_18000.json",),
                                    "eval.random_family:render_random_family"),
    "random_family_cell_h4_36000": (("data/results/random_family_cell_h4_36000.json",),
                                    "eval.random_family:render_random_family"),
    "random_family_validation": (("data/results/random_family_validation.json",),
                                 "eval.random_family:render_random_family_validation"),
    "issue12_large_test": (("data/results/issue12_large_test.json",), "eval.render_issue12:render_issue12"),
    "issue12_n8_test": (("data/results/issue12_n8_test.json",), "eval.render_issue12:render_issue12"),
    "issue12_n8_regression_unet_test": (("data/results/issue12_n8_regression_unet_test.json",), "eval.render_issue12:render_issue12"),
    "issue12_second_order_validation": (("data/results/issue12_second_order_validation.json",), "eval.render_issue12:render_issue12"),
    "issue12_first_order16_validation": (("data/results/issue12_first_order16_validation.json",), "eval.render_issue12:render_issue12"),
    "issue12_diffusion_per_cell_validation": (("data/results/issue12_diffusion_per_cell_validation.json",), "eval.render_issue12:render_issue12"),
    "issue12_noisy_target_validation": (("data/results/issue12_noisy_target_validation.json",), "eval.render_issue12:render_issue12"),
    "issue12_full_mode": (("data/results/issue12_full_mode.json",), "eval.render_issue12:render_issue12_full_mode"),
    "recipe_validation_gain": (tuple(f"data/results/recipe_validation/gain8_{v}_validation.json" for v in (
        "epsilon", "x0", "v", "x0-1500", "x0-k5", "v-datafast", "v-datapercell", "v-mix", "v-gov", "v-gov-h2",
        "v-gov-ddim1", "v-gov-ddim2", "v-gov-ddim5", "v-gov-cell", "v-cell", "v-gov-cell-2000", "v-cell-2000")),
        "eval.recipe_sweep:render_recipe_sweep"),
    "recipe_validation_first_order": (tuple(f"data/results/recipe_validation/first-order8_{v}_validation.json" for v in (
        "epsilon-h2", "v-h0", "v-h2", "v-h2-gov", "v-h2-gov-2000", "v-h4-gov",
        "v-h2-gov-2000-ddim1", "v-h2-gov-2000-ddim2", "v-h2-gov-2000-ddim5", "v-h2-gov-2000-cell",
        "v-h2-2000-cell", "v-h2-2000-cell-k5", "v-h2-2000-cell-k5-open")),
        "eval.recipe_sweep:render_recipe_sweep"),
    **{f"recipe_validation_diffusion_fo_nrmse{k}": (tuple(
        f"data/results/recipe_validation/first-order8_diffusion-v-h{h}-cell-nbr-lead0.5-open{v}_validation.json"
        for h, v in rows), "eval.recipe_sweep:render_nrmse_sweep") for k, rows in NRMSE_SWEEPS.items()},
    "recipe_validation_second_order": (tuple(f"data/results/recipe_validation/second-order8_{v}_validation.json"
                                             for v in ("v-h2-gov-2000", "v-h2-2000-cell", "v-h4-2000-cell",
                                                       "v-h4-6000-cell", "v-h4-6000-cell-open")),
                                       "eval.recipe_sweep:render_recipe_sweep"),
    "results-mimo": (("data/results/study_mimo_gain8.json",), "eval.results_large:render_results_mimo"),
    "results-mimo-random": (("data/results/study_mimo_gain8_random.json",), "eval.results_large:render_results_mimo"),
    "mimo_fit": (("data/results/mimo_fit.json",), "eval.info_limit:render_mimo_fit"),
    "coupling-gain32": (("data/results/coupling_gain32.json",), "eval.coupling:render_coupling"),
    **{f"opening-{k}": ((f"data/results/opening_{k}.json",), "eval.opening:render_opening")
       for k in ("diffusion_fo8", "fo8", "diffusion_fo8_open", "diffusion_fo8_open_init0",
                 "diffusion_fo8_open_init0_noisewide", "gain32", "diffusion_gain32")},
    "mimo_validation": (tuple(f"data/results/recipe_validation/mimo_gain8_{v}_validation.json" for v in (
        "cell", "cell_k5", "cell_init0", "tiny", "tiny_k5", "cell_p512", "cell_p512_k5", "cell_random",
        "cell_random_init0", "cell-global_random_init0", "cell-global_p512_init0", "cell-global_smooth_init0",
        "cell_smooth_init0", "cell-global_rescale_init0", "cell_rescale_init0")),
        "eval.recipe_sweep:render_recipe_sweep"),
    "recipe_validation_diffusion_fo": (tuple(f"data/results/recipe_validation/first-order8_diffusion-v-h2-{v}_validation.json"
                                             for v in ("2000-cell", "2000-cell-k5", "2000-cell-init0", "2000-cell-datafast",
                                                       "6000-cell", "2000-cell-nbr", "2000-cell-nbr-datafast",
                                                       "6000-cell-nbr")),
                                       "eval.recipe_sweep:render_recipe_sweep"),
    "recipe_validation_random_fo": (tuple(f"data/results/recipe_validation/first-order8_random-v-h2-{v}-cell_validation.json"
                                          for v in (2000, 6000)), "eval.recipe_sweep:render_recipe_sweep"),
    "recipe_validation_lead_gain": (tuple(f"data/results/recipe_validation/gain8_{t}v-cell-2000-lead{v}_validation.json"
                                          for t in ("", "diffusion-", "random-") for v in ("0", "0.25", "0.5", "0.75", "1")),
                                    "eval.recipe_sweep:render_lead_validation"),
    "recipe_validation_lead_diffusion_fo": (tuple(
        f"data/results/recipe_validation/first-order8_diffusion-v-h2-6000-cell-nbr{v}_validation.json"
        for v in ("", "-lead0.25", "-lead0.5", "-lead0.75", "-lead0.5-open")), "eval.recipe_sweep:render_recipe_sweep"),
    **{f"recipe_validation_gain32_pid_{t}": (tuple(
        f"data/results/recipe_validation/gain32_{p}v-cell-2000-lead{v}_validation.json"
        for v in PID_SWEEP), "eval.recipe_sweep:render_pid_sweep") for t, p in (("independent", ""), ("diffusion", "diffusion-"))},
    "recipe_validation_gain32_pid_first": (tuple(f"data/results/recipe_validation/gain32_v-cell-2000-{v}_validation.json"
                                                 for v in ("lead0.75-init0", "steps10-lead0.75-init0", "first10-lead0.75-init0",
                                                           "h1-open-lead0.75-init0")),
                                           "eval.recipe_sweep:render_pid_sweep"),
    "recipe_validation2_diffusion_fo": (tuple(
        f"data/results/recipe_validation2/first-order8_diffusion-v-h2-6000-cell-nbr-lead0.5-open-init0{v}_validation2.json"
        for v in TARGET_SWEEP_V2), "eval.recipe_sweep:render_target_sweep"),
    **{f"recipe_validation2_gain32_{t}": (tuple(
        f"data/results/recipe_validation2/gain32_{p}v-cell-2000-lead{lead}-init0{v}_validation2.json"
        for v in ("", "-first1.25", "-first1.5", "-first2.0")), "eval.recipe_sweep:render_target_sweep")
       for t, p, lead in (("independent", "", "0.75"), ("diffusion", "diffusion-", "0.625"))},
    "recipe_validation3_gain32_diffusion_nbr": (tuple(
        f"data/results/recipe_validation3/gain32_diffusion-v-{v}-init0-first1.5_validation3.json"
        for v in ("cell-2000-lead0.625", *(f"cell-nbr-2000-lead{x}" for x in ("0.5", "0.625", "0.75", "1.0")))),
        "eval.recipe_sweep:render_target_sweep"),
    "recipe_validation3_gain32_diffusion_data": (tuple(
        f"data/results/recipe_validation3/gain32_diffusion-v-cell-2000-{v}-init0-first1.5_validation3.json"
        for v in ("lead0.625", *(f"data-{d}-lead{x}" for d in ("fast", "per-cell") for x in ("0.5", "0.625")))),
        "eval.recipe_sweep:render_target_sweep"),
    "recipe_validation4_gain32_diffusion": (tuple(
        f"data/results/recipe_validation4/gain32_diffusion-v-{v}-init0-first1.5{k}_validation4.json"
        for v, k in (("cell-data-per-cell-2000-lead0.625", ""), ("cell-2000-lead0.625", ""),
                     ("cell-data-per-cell-2000-lead0.625", "-still0.85"), ("cell-nbr-data-per-cell-2000-lead0.625", ""),
                     ("cell-nbr-data-per-cell-2000-lead0.625", "-still0.85"),
                     ("cell-nbr-data-per-cell-2000-lead0.5", "-still0.85"))),
        "eval.recipe_sweep:render_target_sweep"),
    "recipe_validation_diffusion": (tuple(f"data/results/recipe_validation/gain8_{v}_validation.json" for v in (
        "diffusion-v-gov", "diffusion-v-2000", "diffusion-v-cell-2000", "diffusion-v-h2-cell-2000")),
        "eval.recipe_sweep:render_recipe_sweep"),
    "plant_switch": (("data/results/plant_switch.json",), "eval.plant_switch_results:render_plant_switch"),
    "plant_switch_cell": (("data/results/plant_switch_cell.json",), "eval.plant_switch_results:render_plant_switch"),
    "plant_switch_validation": (("data/results/plant_switch_validation.json",),
                                "eval.plant_switch_results:render_plant_switch_validation"),
    "distill_closedloop": (("data/results/distill_closedloop.json",), "diffusion.distill_report:render_distill_closedloop"),
    "distill_bench": (("data/bench/bench_student.json",), "diffusion.distill_report:render_distill_bench"),
    "train_variants": (("data/bench/bench_train_variants.json",), "diffusion.distill_report:render_train_variants"),
    "bench_ceiling": (("data/bench/bench_ceiling.json",), "diffusion.distill_report:render_ceiling"),
    "reliability": (("data/reliability.json",), "eval.reliability:render_reliability"),
    "bench_build": (("data/bench/bench_build.json",), "datagen.bench_build:render_bench_build"),
    "bench_quick": (("data/bench/bench_quick.json",), "eval.bench:render_bench_quick"),
    "cartpole_table3": (("data/cartpole/table3_seed0.json", "data/cartpole/table3_seed1.json"),
                        "eval.readme_status:render_cartpole_table3"),
    "readme_check": (("data/readme_check.json",), "eval.readme_status:render_readme_check"),
    "readme_timings": (("data/readme_timings.json",), "eval.readme_status:render_readme_timings"),
}
"""section -> (JSON paths relative to ``ROOT``, ``"module:function"``). Keep it a plain dict."""

_BLOCK = re.compile(r"^<!-- BEGIN rendered:(?P<name>[\w.-]+) -->\n(?P<body>.*?)^<!-- END rendered:(?P=name) -->$",
                    re.S | re.M)


def _load(path: str, root: Path) -> dict:
    p = root / path
    if not p.is_file():
        raise InputError(f"{path}: no such JSON (the README block needs it; regenerate it first)")
    try:
        return json.loads(p.read_text())
    except ValueError as exc:
        raise InputError(f"{path}: not JSON ({exc})") from None


def render_section(section: str, registry: dict | None = None, root: Path = ROOT) -> str:
    """Markdown of one registered section (without the delimiting comments)."""
    reg = REGISTRY if registry is None else registry
    if section not in reg:
        raise InputError(f"README block {section!r} is not in eval.render.REGISTRY")
    paths, target = reg[section]
    mod, _, fn = target.partition(":")
    func = getattr(importlib.import_module(mod), fn)
    data = _load(paths[0], root) if len(paths) == 1 else {p: _load(p, root) for p in paths}
    return func(data).rstrip("\n") + "\n"


def render_text(text: str, registry: dict | None = None, root: Path = ROOT) -> str:
    """``text`` (README content) with every rendered block replaced by its render."""
    reg = REGISTRY if registry is None else registry
    names = [m.group("name") for m in _BLOCK.finditer(text)]
    for begin in re.findall(r"^<!-- BEGIN rendered:([\w.-]+) -->$", text, re.M):
        if names.count(begin) != 1:
            raise InputError(f"README block {begin!r} appears {names.count(begin)} times complete (need one "
                             f"BEGIN and one END line)")
    missing = [s for s in reg if s not in names]
    if missing:
        raise InputError(f"README has no block for registered section {missing[0]!r} "
                         f"(add '<!-- BEGIN rendered:{missing[0]} -->' and its END line)")

    def sub(m: re.Match) -> str:
        name = m.group("name")
        return f"<!-- BEGIN rendered:{name} -->\n{render_section(name, reg, root)}<!-- END rendered:{name} -->"

    return _BLOCK.sub(sub, text)


def render_file(readme: str | os.PathLike | None = None, *, check: bool = False, registry: dict | None = None,
                root: Path = ROOT) -> int:
    """Render ``readme`` (default ``ROOT/README.md``) in place, or with ``check`` compare only.

    Returns the exit code: 0 when written or equal, 1 when ``check`` finds a difference (the differing
    sections and a short diff go to stdout).
    """
    path = Path(readme) if readme is not None else root / "README.md"
    if not path.is_file():
        raise InputError(f"{path}: no such README")
    text = path.read_text()
    new = render_text(text, registry, root)
    if check:
        if new == text:
            print(f"{path}: every rendered block equals its render")
            return 0
        old_blocks = {m.group("name"): m.group("body") for m in _BLOCK.finditer(text)}
        new_blocks = {m.group("name"): m.group("body") for m in _BLOCK.finditer(new)}
        stale = [n for n in new_blocks if old_blocks.get(n) != new_blocks[n]]
        print(f"{path}: differs from its render in {', '.join(stale)}; run `python -m eval render`")
        diff = difflib.unified_diff(text.splitlines(), new.splitlines(), "README.md", "render", lineterm="", n=1)
        sys.stdout.write("\n".join(list(diff)[:40]) + "\n")
        return 1
    if new != text:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(new)
        os.replace(tmp, path)
    print(f"rendered {len(_BLOCK.findall(new))} block(s) of {path}")
    return 0
