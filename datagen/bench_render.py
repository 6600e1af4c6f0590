"""README block ``datagen_scale``: windows/s of ``python -m datagen.bench`` (or the ``datagen`` stage of
``python -m eval bench``) rendered as a table with readings computed from the JSON (``python -m eval render``)."""

from __future__ import annotations

__all__ = ["render_datagen_scale", "render_datagen_ceiling"]


def render_datagen_scale(data: dict) -> str:
    """README block ``datagen_scale`` from the JSON of ``python -m datagen.bench`` (or the ``datagen`` stage of
    ``python -m eval bench``): windows/s end to end per topology and variant, ratios, and readings."""
    data = data.get("stages", {}).get("datagen", data)
    rows, runs, N, T = data["rows"], data["runs"], data["N"], data["T"]

    def f(v, fmt="{:,.0f}"):
        return "–" if v is None else fmt.format(v)

    lines = [f"N = {N}, T = {T}, {runs} runs per timing, median of {data['repeats']}, end to end (plant build, "
             "simulation, shard files, root):", "",
             "| topology | build s | 1 worker | 2 workers | dask (2) | 1 worker lzf | 2 workers lzf | dask lzf | "
             "simulator only | python-control | ratio 1 / 2 workers / dask | 2 workers ÷ 1 | same arrays |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratios = " / ".join(f(r.get(k), "{:.0f}×") for k in ("ratio", "ratio_2w", "ratio_dask"))
        lines.append(f"| {r['topology']} | {r['build_s']:.2f} | {f(r['wps_none'])} | {f(r['wps_2w'])} | "
                     f"{f(r.get('wps_dask'))} | {f(r['wps_lzf'])} | {f(r.get('wps_2w_lzf'))} | "
                     f"{f(r.get('wps_dask_lzf'))} | {f(r['sim_wps'])} | {f(r['ref_wps'])} | {ratios} | "
                     f"{f(r['speedup_2w'], '{:.2f}×')} | {'yes' if r.get('same_arrays') else 'NO'} |")
    speed_ok = [r["topology"] for r in rows if r["speedup_2w"] >= 1.5]
    best = {r["topology"]: max(v for v in (r["ratio"], r["ratio_2w"], r.get("ratio_dask")) if v is not None)
            for r in rows}
    diff = next((r for r in rows if r["topology"] == "diffusion"), None)
    cpu = {(s["topology"], s["executor"], s["workers"], s["compression"]): s for s in data.get("scale", [])}
    lines.append("")
    commit = data.get("git_commit")
    lines.append(f"- Measured at commit {f'`{commit[:10]}`' if commit else 'not recorded'}, "
                 + (f"{data['repeats']} repeats" if data.get("repeats") else "") + "; a target is met only when "
                 "every repeat is inside it.")
    if diff is not None:
        c1, c2 = cpu.get(("diffusion", "process", 1, "none")), cpu.get(("diffusion", "process", 2, "none"))
        cpu_note = (f" (CPU seconds of all processes: {c1['cpu_s']:.2f} with one worker, {c2['cpu_s']:.2f} with two)"
                    if c1 and c2 else "")
        sp = diff.get("speedup_2w_spread")
        verdict = ("not met" if diff["speedup_2w"] < 1.5 else "not established (spread of the repeats not recorded)"
                   if sp is None else "met" if min(sp) >= 1.5 else "not met (a repeat is below it)")
        spread = f" (repeats {sp[0]:.2f}–{sp[2]:.2f}×)" if sp and sp[0] != sp[2] else ""
        same = "identical arrays" if diff.get("same_arrays") else "arrays DIFFER"
        lines.append(f"- Two workers ÷ one at diffusion, wall clock: {diff['speedup_2w']:.2f}×{spread}, {same}: "
                     f"target ≥ 1.5× {verdict}{cpu_note}; ≥ 1.5× in {len(speed_ok)} of {len(rows)} topologies.")
        if diff.get("projected_speedup_2w") is not None:
            proj = [r["topology"] for r in rows if (r.get("projected_speedup_2w") or 0) >= 1.5]
            lines.append(f"- Projected for an idle 2-core machine from those CPU seconds (main process + the busier "
                         f"worker; not a wall-clock measurement): {diff['projected_speedup_2w']:.2f}× at diffusion, "
                         f"≥ 1.5× in {len(proj)} of {len(rows)} topologies ("
                         + ", ".join(f"{r['topology']} {r['projected_speedup_2w']:.2f}×" for r in rows) + ").")
    low = [t for t, v in best.items() if v < 100]
    lines.append(f"- End to end ≥ 100× python-control with one worker in {sum(r['ratio'] >= 100 for r in rows)} of "
                 f"{len(rows)} topologies, with the best variant in {sum(v >= 100 for v in best.values())} of "
                 f"{len(rows)} (" + ", ".join(f"{t} {v:.0f}×" for t, v in best.items()) + "): target ≥ 100× for "
                 "every topology " + ("met" if not low else f"not met ({', '.join(low)})") + ".")
    dflt = [r for r in rows if r.get("sim_wps_default_blas") is not None]
    if dflt:
        lines.append("- Simulator only, the toolkit's one BLAS thread against a default "
                     f"{dflt[0]['default_blas_threads']}-thread BLAS pool (a user's environment before issue 19): "
                     + ", ".join(f"{r['topology']} {r['sim_wps']:,.0f} vs {r['sim_wps_default_blas']:,.0f} windows/s"
                                 for r in dflt) + ".")
    lines.append(f"- Identical arrays for every worker count and executor in "
                 f"{sum(bool(r.get('same_arrays')) for r in rows)} of {len(rows)} topologies.")
    wm = data.get("worker_memory") or []
    if wm:
        lines.append("- Peak memory of the largest pool worker (2 workers, diffusion): " + ", ".join(
            f"{m['worker_peak_mib']:.0f} MiB at R = {m['runs']:,}" for m in wm)
            + f" (one shard = {wm[0]['shard_runs']} runs); main process "
            + ", ".join(f"{m['main_peak_mib']:.0f} MiB" for m in wm) + ".")
    mem = data.get("memory")
    if mem:
        lines.append(f"- One process, R = {mem['runs']:,}: peak resident memory {mem['peak_rss_mib']:.0f} MiB, "
                     f"{mem['file_gib']:.2f} GiB written.")
    inter = data.get("interconnect") or []
    if inter:
        lines.append("- python-control's own `interconnect` of the grid takes " + ", ".join(
            f"{i['interconnect_s']:.2f} s at N = {i['N']}" for i in inter) + " (the reference uses `control.ss` "
            "of the same dense matrices).")
    loads = [s["load"] for s in data.get("scale", [])]
    if loads:
        lines.append(f"- Load average during the timings: {min(loads):.1f}–{max(loads):.1f} on "
                     f"{data.get('cpu_count', '?')} cores (other jobs share the machine).")
    return "\n".join(lines)


def render_datagen_ceiling(data: dict) -> str:
    """Markdown for the README block ``datagen_ceiling`` (``scripts/datagen_ceiling.py``'s JSON): what each stage
    of generation reaches alone, as a ratio to python-control, beside what issue 15's 100x would need."""
    c = data["config"]
    lines = [f"N = {c['N']}, T = {c['T']}, {c['runs']} runs, median of {c['repeats']} (interleaved), commit "
             f"`{(data.get('git_commit') or 'unknown')[:10]}`, load average {data['load_average']:.1f} on "
             f"{data['cores']} cores. Windows/s of each stage alone and its ratio to python-control:", "",
             "| topology | python-control | writer only | ratio | memory copy only | ratio | simulator only | ratio "
             "| 100× needs | GB/s needed | writer GB/s | 2-core bound |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def bound(r):  # two cores busy all the time, each window's simulation and writing done once, nothing else
        return data["cores"] / (1 / r["sim_wps"] + 1 / r["write_wps"]) / r["ref_wps"]

    for r in data["rows"]:
        lines.append(f"| {r['topology']} | {r['ref_wps']:,.0f} | {r['write_wps']:,.0f} | {r['write_ratio']:.0f}× | "
                     f"{r['copy_wps']:,.0f} | {r['copy_ratio']:.0f}× | {r['sim_wps']:,.0f} | {r['sim_ratio']:.0f}× | "
                     f"{r['needed_wps']:,.0f} | {r['needed_gb_per_s']:.2f} | {r['write_gb_per_s']:.2f} | "
                     f"{bound(r):.0f}× |")
    lines.append("")
    below = [r["topology"] for r in data["rows"] if data["cores"] * r["write_ratio"] < 100]
    lines.append(f"- The writer alone, with no simulation, and counting {data['cores']} writers as {data['cores']} "
                 f"times one: below 100× python-control in {len(below)} of {len(data['rows'])} topologies"
                 + (f" ({', '.join(below)})" if below else "") + ".")
    capped = [r["topology"] for r in data["rows"] if bound(r) < 100]
    lines.append(f"- 2-core bound: {data['cores']} cores doing nothing but each window's simulation and writing "
                 f"(their CPU costs measured alone, added): {data['cores']} / (1/simulator + 1/writer), as a ratio "
                 f"to python-control. Below 100× in {len(capped)} of {len(data['rows'])} topologies"
                 + (f" ({', '.join(capped)})" if capped else "") + ": with this simulator and writer the target "
                 "cannot be reached on this machine, however the work is split.")
    mimo = next((r for r in data["rows"] if "flop_per_window" in r), None)
    if mimo:
        lines.append(f"- `mimo`: {mimo['flop_per_window'] / 1e6:.2f} MFLOP per window (dense `A x + B u`, `C x`); "
                     f"the simulator does {mimo['sim_gflops']:.0f} GFLOP/s, 100× python-control needs "
                     f"{mimo['needed_gflops']:.0f} GFLOP/s; this machine's float32 GEMM on one thread: "
                     f"{data['sgemm_gflops_one_thread']:.0f} GFLOP/s.")
    return "\n".join(lines)
