"""README renderers of the distilled student (issue 13): pure functions of committed JSON.

    render_distill_bench(json.load(open("data/bench/bench_student.json")))          # section distill_bench
    render_distill_closedloop(json.load(open("data/results/distill_closedloop.json")))  # section distill_closedloop
    render_ceiling(json.load(open("data/bench/bench_ceiling.json")))                 # section bench_ceiling

``render_distill_bench`` also takes an ``eval bench`` JSON (its ``stages.control.student_rows``).
"""

from __future__ import annotations

__all__ = ["render_distill_bench", "render_distill_closedloop", "render_train_variants", "render_ceiling"]


def _student_rows(data: dict) -> list[dict]:
    if "rows" in data and data["rows"] and "variant" in data["rows"][0]:
        return data["rows"]
    stages = data.get("stages", {})
    if "student" in stages:
        return stages["student"]["rows"]
    return stages.get("control", {}).get("student_rows", [])


def render_distill_bench(data: dict) -> str:
    """Markdown table: ms per act and per cell beside one bare UNet forward, per N, B and variant."""
    rows = _student_rows(data)
    lines = ["| preset | N | B | variant | network passes | act ms (median) | bare network ms | act / bare | µs per cell | "
             "cell-actions per ms |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.get('preset', 'tiny')} | {r['N']} | {r['B']} | {r['variant']} | {r['unet_passes']} | {r['act_ms']:.2f} | "
                     f"{r['bare_unet_ms']:.2f} | {r['ratio_to_bare']:.2f} | {r['us_per_cell']:.3f} | "
                     f"{r['cell_actions_per_ms']:.0f} |")
    read = []
    for preset in dict.fromkeys(r.get("preset", "tiny") for r in rows):
        b1 = [r for r in rows if r["N"] == 32 and r["B"] == 1 and r.get("preset", "tiny") == preset]
        b64 = [r for r in rows if r["N"] == 32 and r["B"] == 64 and r.get("preset", "tiny") == preset]
        if b1:
            best = min(b1, key=lambda r: r["act_ms"])
            read.append(f"{preset}, N = 32, B = 1: best {best['variant']} {best['act_ms']:.1f} ms per act = "
                        f"{best['ratio_to_bare']:.2f} bare forwards (targets <= 20 ms: "
                        f"{'met' if best['act_ms'] <= 20 else 'missed'}; <= 2.5 forwards: "
                        f"{'met' if max(r['ratio_to_bare'] for r in b1) <= 2.5 else 'missed'} in "
                        f"{sum(r['ratio_to_bare'] <= 2.5 for r in b1)} of {len(b1)} variants)")
        if b64:
            best = max(b64, key=lambda r: r["cell_actions_per_ms"])
            read.append(f"{preset}, N = 32, B = 64: best {best['variant']} {best['cell_actions_per_ms']:.0f} "
                        f"cell-actions per ms (target >= 500: {'met' if best['cell_actions_per_ms'] >= 500 else 'missed'})")
    stage = data.get("stages", {}).get("student")
    if stage is not None:  # a ``python -m eval bench --only student`` JSON
        cores = data.get("machine", {}).get("threads", {}).get("available_cores", "?")
        read.append(f"threads: the controller's own choice per row (the bare forward with the same count); "
                    f"1-min load average {stage.get('load_average_start', float('nan')):.1f} on {cores} cores at "
                    f"the start, commit `{str(stage.get('git_commit'))[:10]}`")
    elif data.get("load_average") is not None:
        read.append(f"{data.get('threads', '?')} torch thread(s), 1-min load average {data['load_average']:.1f} on "
                    f"{data.get('cpu_count', '?')} CPUs at the end")
    return "\n".join(lines) + "\n\n" + "; ".join(read) + "."


def render_distill_closedloop(data: dict) -> str:
    """Markdown table: median band reward per scenario of teacher k = 5, teacher k = 1, student, oracle."""
    res = data["results"]
    scenarios = list(res)
    ctls = list(res[scenarios[0]])
    passes = data.get("unet_passes_per_act", {})
    secs = data.get("controller_seconds", {})
    head = "| scenario | " + " | ".join(f"{c}" for c in ctls) + " |"
    lines = [head, "|---" * (len(ctls) + 1) + "|"]
    for s in scenarios:
        cells = []
        for c in ctls:
            r = res[s][c]
            rt = r.get("ratio_to_teacher")
            cells.append(f"{r['median_band_reward']:.3f} ({rt:.3f})" if rt is not None else f"{r['median_band_reward']:.3f}")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines.append("| UNet passes per act | " + " | ".join(str(passes.get(c, "–")) for c in ctls) + " |")
    lines.append("| controller seconds (all scenarios) | " + " | ".join(f"{secs[c]:.1f}" if c in secs else "–" for c in ctls) + " |")
    student = next((c for c in ctls if c.startswith("student")), None)
    read = []
    if student:
        gaps = [res[s][student]["ratio_to_teacher"] for s in scenarios]
        within = sum(g >= 0.98 for g in gaps)
        read.append(f"student / teacher (k = 5) ratio {min(gaps):.3f}–{max(gaps):.3f}: within 2% in {within} of "
                    f"{len(scenarios)} scenarios")
        t5 = next((c for c in ctls if c.endswith("k5")), None)
        if t5 and t5 in secs and student in secs and secs[student] > 0:
            read.append(f"{secs[t5] / secs[student]:.0f}× less controller time than the teacher with k = 5")
    read.append(data.get("size_note", ""))
    return "\n".join(lines) + "\n\n" + "; ".join(r for r in read if r) + "."


def render_train_variants(data: dict) -> str:
    """Markdown table of ``diffusion.bench_train_variants``: steps/s, cells/s and CPU speed-up per variant,
    and the bare loop's phase profile (a ``python -m eval bench --only train-variants`` JSON or its stage)."""
    data = data.get("stages", {}).get("train-variants", data)
    rows = data["rows"]
    lines = ["| preset | N | variant | steps/s | cells/s | steps per CPU-s | CPU speed-up vs bare fp32 |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['preset']} | {r['N']} | {r['variant']} | {r['steps_per_s']:.2f} | {r['cells_per_s']:,.0f} | "
                     f"{r['steps_per_cpu_s']:.2f} | {r['cpu_speedup_vs_bare_fp32']:.2f}× |")
    prof = data.get("profile_rows", [])
    read = []
    if prof:
        unet = [p["forward_pct"] + p["backward_pct"] for p in prof]
        read.append(f"UNet forward + backward {min(unet):.0f}–{max(unet):.0f}% of a bare step (optimizer "
                    f"{min(p['optimizer_pct'] for p in prof):.1f}–{max(p['optimizer_pct'] for p in prof):.1f}%, EMA "
                    f"≤ {max(p['ema_pct'] for p in prof):.1f}%, data ≤ {max(p['data_pct'] for p in prof):.1f}%)")
    for name in ("project fp32", "bare channels-last", "bare fused AdamW", "bare bf16"):
        sp = [r["cpu_speedup_vs_bare_fp32"] for r in rows if r["variant"] == name]
        if sp:
            read.append(f"{name} {min(sp):.2f}–{max(sp):.2f}× bare fp32 per CPU-second")
    best = [r for r in rows if r["preset"] == "tiny" and r["N"] == 16]
    if best:
        b = max(best, key=lambda r: r["cpu_speedup_vs_bare_fp32"])
        read.append(f"tiny N = 16: best {b['variant']} {b['cpu_speedup_vs_bare_fp32']:.2f}× (target 1.5×: "
                    f"{'met' if b['cpu_speedup_vs_bare_fp32'] >= 1.5 else 'missed'})")
    if data.get("load_average") is not None:
        read.append(f"{data.get('threads', '?')} torch thread, {data.get('steps', '?')} steps per loop, load average "
                    f"{data['load_average']:.0f} on {data.get('cpu_count', '?')} CPUs (wall steps/s are load-bound; "
                    f"compare the CPU columns)")
    return "\n".join(lines) + "\n\n" + "; ".join(read) + "."


def render_ceiling(data: dict) -> str:
    """Markdown of ``diffusion.bench_ceiling`` (a ``python -m eval bench --only ceiling`` JSON or its stage): each
    workload's counted arithmetic against the best dense kernel of the same process, and what that allows of
    issue 13's training and cell-actions targets."""
    from .bench_ceiling import CELL_ACTIONS_TARGET, TRAIN_TARGET

    data = data.get("stages", {}).get("ceiling", data)
    ceil, thr = data["ceiling"], data["threads"]
    lines = ["| workload | counted GFLOP | CPU s (median) | achieved GFLOP/s (fastest) | share of the ceiling | "
             "bound: ceiling ÷ achieved | cell-actions per ms | GFLOP/s for 500 per ms |",
             "|---|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        cells = (f"{r['cell_actions_per_ms']:,.0f} | {r['needed_gflops']:,.0f}" if "needed_gflops" in r else "n/a | n/a")
        lines.append(f"| {r['workload']} | {r['gflop']:.2f} | {r['cpu_s']:.3f} | {r['achieved_gflops']:.1f} | "
                     f"{100 * r['share_of_ceiling']:.0f}% | {r['bound']:.2f}× | {cells} |")
    kern = ", ".join(f"{k} {v:.1f}" for k, v in ceil["kernels_gflops"].items())
    read = [f"ceiling: the best dense float32 kernel on one thread in the same process (fastest repeat), "
            f"{ceil['best_kernel']} at {ceil['ceiling_gflops']:.1f} GFLOP/s ({kern})"]
    for r in data["rows"]:
        if r["unit"] == "steps":
            need = TRAIN_TARGET * r["share_of_ceiling"]
            verdict = ("out of reach of a faster implementation of the same arithmetic on this machine" if need > 1
                       else "not ruled out by the arithmetic, but only with its convolutions nearer the best kernel's "
                            "rate than oneDNN runs them")
            read.append(f"{r['workload']}: {100 * r['share_of_ceiling']:.0f}% of the ceiling (at the ceiling's "
                        f"rate {r['bound']:.2f}× faster per CPU-second); the training target {TRAIN_TARGET:g}× needs "
                        f"{100 * need:.0f}% of it: {verdict}")
        elif "needed_gflops" in r:
            over = r["needed_over_ceiling_all_cores"]
            verdict = (f"out of reach of this network on this machine ({over:.1f}× the ceiling on all "
                       f"{thr['cores']} cores)" if over > 1 else
                       f"within the ceiling on all {thr['cores']} cores ({over:.2f}× of it)")
            read.append(f"{r['workload']}: {CELL_ACTIONS_TARGET:g} cell-actions per ms needs "
                        f"{r['needed_gflops']:,.0f} GFLOP/s of counted arithmetic: {verdict}; measured "
                        f"{r['cell_actions_per_ms']:,.0f} on one thread")
    sp = thr["speedups"]
    wall = thr["speedup_all_cores"]
    read.append(f"the training step on all {thr['cores']} cores: {wall:.2f}× the wall steps/s of one thread "
                f"(repeats {min(sp):.2f}–{max(sp):.2f}×; `diffusion train --threads {thr['cores']}`), "
                f"{'≥' if wall >= TRAIN_TARGET else 'below'} {TRAIN_TARGET:g}× while the cores are free; the "
                f"automatic choice stays one thread on 2 cores")
    if data.get("load_average") is not None:
        read.append(f"load average {data['load_average']:.1f} on {data.get('cpu_count', '?')} CPUs at the end, "
                    f"commit `{str(data.get('git_commit'))[:10]}`")
    return "\n".join(lines) + "\n\n" + "; ".join(read) + "."
