"""``python -m eval bench``: every benchmark of DESIGN §7 in one process run, JSON plus a printed table.

Each stage owns its benchmark (``datagen.bench_build``, ``datagen.bench``, ``diffusion.bench_train``,
``diffusion.bench_control``, ``eval.bench_closedloop``) and returns a dict whose ``rows`` is a list of flat
dicts; this module runs them, records the machine and its thread settings (environment variables, cores,
torch and BLAS pools: ``machine.threads``), and prints one table per stage. Every stage runs with the
toolkit's own thread choices (``datagen.threads``), as a user gets them with no environment variable set;
rows with ``threads: "default"`` give the same work in torch's default thread count where that differs. Every stage measures its reference (python-control, a bare diffusers loop) in
the same run, so the ratios are comparable even on a noisy machine.
"""

from __future__ import annotations

import importlib
import json
import os
import platform
import time
from pathlib import Path

from datagen.outputs import atomic_path, make_parents, write_failure
from datagen.errors import InputError
from datagen.plaintext import format_table
from datagen.provenance import package_versions

__all__ = ["STAGES", "DEFAULT_STAGES", "QUICK_TARGET_S", "machine_info", "run_all", "render_bench_quick",
           "render_performance"]

STAGES = {
    "build": "datagen.bench_build",
    "datagen": "datagen.bench",
    "train": "diffusion.bench_train",
    "control": "diffusion.bench_control",
    "closedloop": "eval.bench_closedloop",
    "student": "diffusion.bench_student",
    "train-variants": "diffusion.bench_train_variants",
    "ceiling": "diffusion.bench_ceiling",
}
"""Benchmark stage name -> module with ``run_bench(quick: bool) -> dict``."""

DEFAULT_STAGES = ("build", "datagen", "train", "control", "closedloop")
"""What ``eval bench`` runs without ``--only``: ``student`` and ``train-variants`` are the control and train
stages' ``student_rows`` / ``variant_rows`` on their own (the README's issue-13 tables); ``ceiling`` is what
bounds issue 13's speed targets (``diffusion.bench_ceiling``)."""


def machine_info() -> dict:
    """Where the numbers were measured: CPU, cores, torch device that accelerate would pick."""
    from datagen.threads import thread_settings

    info = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "versions": package_versions(), "threads": thread_settings()}
    try:
        import torch

        info["torch_threads"] = torch.get_num_threads()
        info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
        from accelerate import Accelerator

        info["accelerate_device"] = str(Accelerator().device)
    except Exception as exc:  # an absent GPU stack must not stop a CPU benchmark
        info["device_error"] = str(exc)
    return info


def _stage_provenance(machine: dict, commit: str | None) -> dict:
    """What every stage records about itself (a merged JSON holds stages of several runs)."""
    return {"git_commit": commit, "versions": machine.get("versions"), "threads": machine.get("threads"),
            "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "load_average_start": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}


def run_all(stages: list[str], quick: bool, out: str | os.PathLike | None = None, merge: bool = False) -> dict:
    """Run the named stages' benchmarks; write JSON to ``out`` (atomically) when given.

    Every stage records its own provenance (``git_commit``, ``versions``, ``threads``, ``measured_at``).
    With ``merge`` the other stages of an existing ``out`` are kept as they are (a JSON of the same
    ``quick`` mode), so a long stage need not be measured again to refresh a short one; ``merged_from``
    lists the stages kept.
    """
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise InputError(f"unknown benchmark stage {unknown[0]!r}; stages are {','.join(STAGES)}")
    kept: dict = {}
    if out:  # fail on a bad path before minutes of measuring
        if Path(out).is_dir():
            raise InputError(f"--out {str(out)!r} is a folder; give a file name")
        make_parents(out)
        tmp = atomic_path(out)
        if merge and Path(out).is_file():
            try:
                old = json.loads(Path(out).read_text())
            except ValueError as exc:
                raise InputError(f"--merge: {str(out)!r} is not JSON ({exc})") from None
            if bool(old.get("quick")) != bool(quick):
                raise InputError(f"--merge: {str(out)!r} is a {'quick' if old.get('quick') else 'full'} bench; "
                                 f"run the same mode")
            kept = {k: v for k, v in old.get("stages", {}).items() if k not in stages}
    from datagen.provenance import git_commit

    t_all = time.perf_counter()
    machine, commit = machine_info(), git_commit()
    result = {"quick": quick, "machine": machine, "git_commit": commit, "stages": {}}
    if kept:
        result["merged_from"] = sorted(kept)
    for stage in [s for s in STAGES if s in stages or s in kept]:
        if stage in kept:
            result["stages"][stage] = kept[stage]
            continue
        t0 = time.perf_counter()
        prov = _stage_provenance(machine, commit)
        mod = importlib.import_module(STAGES[stage])
        res = mod.run_bench(quick=quick)
        res["wall_seconds"] = time.perf_counter() - t0
        res.update({k: v for k, v in prov.items() if k not in res})
        result["stages"][stage] = res
        print(f"\n== {stage} ({res['wall_seconds']:.1f} s) ==")
        print(format_table(res.get("rows", [])))
        for key, val in res.items():  # further tables of a stage (e.g. default-environment rows)
            if key != "rows" and isinstance(val, list) and val and all(isinstance(v, dict) for v in val):
                print(f"-- {key} --\n{format_table(val)}")
        for note in res.get("notes", []):
            print(f"note: {note}")
    result["total_wall_seconds"] = time.perf_counter() - t_all
    if out:
        try:
            Path(tmp).write_text(json.dumps(result, indent=1))
            os.replace(tmp, out)
        except OSError as exc:
            raise write_failure(exc, out) from None
        finally:
            Path(tmp).unlink(missing_ok=True)
    return result


QUICK_TARGET_S = 120.0
"""``eval bench --quick`` finishes within two minutes on a quiet 2-core machine (issue 19)."""


def render_bench_quick(data: dict) -> str:
    """One line per stage of an ``eval bench --quick`` JSON: wall seconds and thread settings, and the total
    against the README's two-minute promise (met / not met, from the JSON)."""
    stages = data.get("stages", {})
    th = data.get("machine", {}).get("threads", {})
    env = [f"{k}={v}" for k, v in th.get("env", {}).items() if v]
    total = data.get("total_wall_seconds") or sum(float(s.get("wall_seconds", 0.0)) for s in stages.values())
    lines = ["| stage | wall s |", "|---|---|"]
    lines += [f"| {name} | {float(s.get('wall_seconds', 0.0)):.1f} |" for name, s in stages.items()]
    load = data.get("stages", {}).get("build", {}).get("load_average")
    missing = [s for s in DEFAULT_STAGES if s not in stages]
    verdict = ("not met" if total > QUICK_TARGET_S else "met") if not missing else \
        f"not established (stages {', '.join(missing)} not in this JSON)"
    commit = data.get("git_commit")
    lines += ["", f"`python -m eval bench{' --quick' if data.get('quick') else ''}` took {total:.0f} s in all: "
                  f"2-minute target {verdict}; measured with "
                  + ((f"{', '.join(env) if env else 'no thread environment variable set'}, "
                      f"{th.get('available_cores', '?')} cores, torch's default {th.get('torch_default_threads', '?')} "
                      f"threads") if th else "thread settings not recorded (a JSON from before the bench recorded them)")
                  + (f", load average {load:.1f}" if load is not None else "")
                  + ", commit " + (f"`{commit[:10]}`" if commit else "not recorded") + "."]
    return "\n".join(lines)


# -- README block (``python -m eval render``, section "performance") ------------------------------------------
def _target(spread, median, ok) -> str:
    """``met`` only when every repeat is inside the target; ``missed`` when the median is outside."""
    if median is None:
        return "not measured"
    if not ok(median):
        return "missed"
    if spread is None:
        return "not established (median inside; spread of the repeats not recorded)"
    return "met" if all(ok(v) for v in spread) else "not met (the spread crosses it)"


def _num(v, fmt="{:,.0f}") -> str:
    return "–" if v is None else fmt.format(v)


def _spread_text(spread, median, fmt="{:,.0f}") -> str:
    if spread is None:
        return _num(median, fmt)
    return f"{fmt.format(spread[1])} ({fmt.format(spread[0])}–{fmt.format(spread[2])})"


def render_performance(data: dict) -> str:
    """README block of a ``python -m eval bench`` JSON: one table per stage, min/median/max where the JSON has
    the repeats, and each target judged on the whole spread (``_target``)."""
    m, st = data["machine"], data["stages"]
    commit = f"`{data['git_commit'][:10]}`" if data.get("git_commit") else "not recorded"
    v = m.get("versions", {})
    out = [f"Measured by `python -m eval bench` ({'quick' if data.get('quick') else 'full'}): {m.get('platform')}, "
           f"{m.get('cpu_count')} CPU cores, torch {v.get('torch')}, {m.get('torch_threads')} thread(s), device "
           f"{m.get('accelerate_device')}; commit {commit}. Cells: "
           f"median (min–max over the repeats) where the JSON records the repeats, else the median alone. "
           f"These machines are shared: compare ratios measured in the same run."]
    by_commit: dict = {}
    for name, stage in st.items():
        c = stage.get("git_commit")
        key = (f"commit `{c[:10]}`" if c else "commit not recorded") + (
            f", {stage['measured_at']}" if stage.get("measured_at") else "")
        by_commit.setdefault(key, []).append(name)
    if len(by_commit) > 1 or data.get("merged_from"):
        out.append("Stages by run: " + "; ".join(f"{', '.join(names)}: {key}" for key, names in by_commit.items())
                   + ".")
    g = st.get("datagen")
    if g:
        out += ["", f"**Generation**, N = {g['N']}, T = {g['T']}, {g['runs']:,} runs per timing, {g['repeats']} "
                f"repeats (end to end: plant build, simulation, HDF5 writing; reference: python-control "
                f"`forced_response` one run at a time):", "",
                "| topology | build s | windows/s none | lzf | 2 workers | simulator only | python-control | ratio "
                "| simulator ratio |", "|---|---|---|---|---|---|---|---|---|"]
        for r in g["rows"]:
            out.append(f"| {r['topology']} | {_spread_text(r.get('build_s_spread'), r['build_s'], '{:.2f}')} | "
                       f"{_spread_text(r.get('wps_none_spread'), r['wps_none'])} | "
                       f"{_spread_text(r.get('wps_lzf_spread'), r['wps_lzf'])} | "
                       f"{_spread_text(r.get('wps_2w_spread'), r.get('wps_2w'))} | {_num(r['sim_wps'])} | "
                       f"{_num(r['ref_wps'])} | {r['ratio']:.0f}× | {r['sim_ratio']:.0f}× |")
        rows = g["rows"]
        worst_build = max(rows, key=lambda r: r["build_s"])
        worst_wps = min(rows, key=lambda r: r["wps_none"])
        worst_sim = min(rows, key=lambda r: r["sim_ratio"])
        out += ["", "Targets: build ≤ 1 s: " + _target(worst_build.get("build_s_spread"), worst_build["build_s"],
                                                      lambda x: x <= 1.0)
                + f"; ≥ 10,000 windows/s uncompressed: " + _target(worst_wps.get("wps_none_spread"),
                                                                   worst_wps["wps_none"], lambda x: x >= 1e4)
                + f"; ≥ 100× python-control end to end: missed in "
                f"{sum(r['ratio'] < 100 for r in rows)} of {len(rows)} topologies, by the simulator alone: missed in "
                f"{sum(r['sim_ratio'] < 100 for r in rows)} of {len(rows)} (lowest {worst_sim['topology']}, "
                f"{worst_sim['sim_ratio']:.0f}×)."]
        ic = g.get("interconnect") or []
        if ic:
            out.append("python-control's `interconnect` on the same grid: " + ", ".join(
                f"{r['interconnect_s']:.3g} s at N = {r['N']}" for r in ic) + " (one timing each).")
        mem = g.get("memory")
        if mem:
            out.append(f"Streaming (`{mem['command']}`): {mem['file_gib']:.1f} GiB, {mem['runs'] * (mem['T'] - 1):,} "
                       f"windows in {mem['seconds']:.1f} s, peak resident memory {mem['peak_rss_mib']:.0f} MiB.")
    t = st.get("train")
    if t:
        out += ["", f"**Training**, batch {t['batch_size']}, {t['mode']}, {t['steps']} steps × {t['repeats']} repeats; "
                f"the project loop against a bare diffusers loop (same model, batch, optimiser):", "",
                "| preset | N | project steps/s | bare steps/s | wall overhead | CPU-time overhead | data wait |",
                "|---|---|---|---|---|---|---|"]
        verdicts = []
        for name, p in t["presets"].items():
            wall = [100 * x for x in p.get("overhead_per_repeat", [])]
            cpu = [100 * x for x in p.get("cpu_overhead_per_repeat", [])]
            ws = [min(wall), sorted(wall)[len(wall) // 2], max(wall)] if wall else None
            cs = [min(cpu), sorted(cpu)[len(cpu) // 2], max(cpu)] if cpu else None
            out.append(f"| {name} | {p['grid']} | {p['project_steps_per_s']:.2f} | {p['bare_steps_per_s']:.2f} | "
                       f"{_spread_text(ws, 100 * p['overhead'], '{:+.1f}%')} | "
                       f"{_spread_text(cs, 100 * p['cpu_overhead'], '{:+.1f}%')} | {100 * p['data_wait_share']:.2f}% |")
            verdicts.append(f"{name} {_target(ws, 100 * p['overhead'], lambda x: x <= 5.0)}")
        out += ["", "Target ≤ 5% wall overhead per repeat: " + "; ".join(verdicts) + "."]
    c = st.get("control")
    if c:
        rows = c["rows"]
        out += ["", f"**Control**, one control step at N = {c['grid']} (ms; median, min–max over the repeats where "
                f"recorded; `~`: extrapolated from fewer denoising steps), and the sampling loop's overhead over the "
                f"bare UNet calls measured in the same run:", "",
                "| preset | B | sampler | dtype | ms per control step | repeats | overhead over bare UNet |",
                "|---|---|---|---|---|---|---|"]
        for r in rows:
            ms = r["ms_per_control_step"]
            spread = [r["min_ms"], ms, r["max_ms"]] if "max_ms" in r else None
            cell = (f"~{ms:,.0f}" if r["extrapolated"] else _spread_text(spread, ms, "{:,.0f}")
                    if spread else f"{ms:,.0f} (min {r['min_ms']:,.0f})" if r["repeats"] > 1 else f"{ms:,.0f}")
            dtype = r["dtype"] + (" (torch's default threads)" if r.get("thread_choice") == "torch default" else "")
            out.append(f"| {r['preset']} | {r['B']} | {r['sampler'].upper()}-{r['steps']} | {dtype} | {cell} | "
                       f"{r['repeats']} | {100 * r['overhead']:+.0f}% |")
        tiny = next((r for r in rows if r["preset"] == "tiny" and r["B"] == 1 and r["sampler"] == "ddim"
                     and r["dtype"] == "float32" and r.get("thread_choice", "toolkit") == "toolkit"), None)
        if tiny:
            spread = [tiny["min_ms"], tiny["ms_per_control_step"], tiny["max_ms"]] if "max_ms" in tiny else None
            verdict = _target(spread, tiny["ms_per_control_step"], lambda x: x <= 100.0)
            out += ["", f"Target ≤ 100 ms for tiny at B = 1 (DDIM-10, float32): {verdict} (median "
                    f"{tiny['ms_per_control_step']:.0f} ms, min {tiny['min_ms']:.0f} ms)."]
        measured = [r for r in rows if not r["extrapolated"] and r["sampler"] == "ddim"]
        if measured:
            ov = [100 * r["overhead"] for r in measured]
            out.append(f"Sampling-loop overhead over bare UNet calls (measured DDIM rows): {min(ov):+.0f}% to "
                       f"{max(ov):+.0f}%.")
    cl = st.get("closedloop")
    if cl:
        r0 = cl["rows"][0]
        out += ["", f"**Closed loop** (N = {r0['N']}, B = {r0['B']}, plant included): " + ", ".join(
            f"{r['controller']} {r['control_steps_per_s']:,.1f} control steps/s" for r in cl["rows"]) + "."]
    return "\n".join(out)
