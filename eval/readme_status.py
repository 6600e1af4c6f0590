"""README lines about README itself (issue 20), rendered from committed JSON by ``python -m eval render``.

- ``render_readme_check(data)``: the last result of ``bash scripts/readme_check.sh`` (``data/readme_check.json``).
- ``render_readme_timings(data)``: how long ``bash scripts/demo.sh`` and ``bash scripts/test.sh`` took from a
  fresh clone (``data/readme_timings.json``, written by ``python scripts/readme_timings.py``).
"""

from __future__ import annotations

import json

__all__ = ["render_readme_check", "render_readme_timings", "render_cartpole_table3", "duration"]


def duration(seconds: float) -> str:
    """``437`` -> ``"7 min 17 s"``; under a minute ``"42 s"``."""
    s = int(round(float(seconds)))
    return f"{s // 60} min {s % 60} s" if s >= 60 else f"{s} s"


def render_readme_check(data: dict) -> str:
    """One line: commit, date, size, pass/fail, commands ok / failed / skipped / not reached, wall time."""
    commit, day = str(data["commit"])[:10], str(data["date"])[:10]
    skipped = data["commands_skipped"]
    head = f"`bash scripts/readme_check.sh` at commit `{commit}` ({day}), `README_CHECK_SIZE={data['size']}`: "
    where = (f"{duration(data['wall_seconds'])} wall on {data['machine']['cores']} shared cores (load average "
             f"{data['machine']['load_average_1min_at_end']} at the end)")
    if data["result"] == "pass":
        body = (f"**pass**: {data['commands_ok']} of {data['commands_ok']} commands run exited 0; {skipped} lines "
                f"skipped as marked or as synopses (each listed with its reason in `data/readme_check.json`); {where}."
                + _quick_times(data))
    elif data["result"] == "incomplete":
        last = next((c for c in reversed(data.get("commands", [])) if "exit_code" in c), None)
        body = (f"**incomplete** ({data.get('incomplete')}): {data['commands_ok']} commands exited 0, none failed"
                + (f", the last README line {last['line']} (`{last['readme']}`)" if last else "")
                + f"; {data['commands_not_reached']} not reached, {skipped} skipped; {where}.")
    else:
        f = data.get("first_failure") or {}
        at = (f"README line {f['line']} (`{f['readme']}`) exited {f['exit_code']}" if f
              else f"the check exited {data['exit_code']}")
        body = (f"**FAIL**: {at} after {data['commands_ok']} commands exited 0; {data['commands_not_reached']} "
                f"not reached, {skipped} skipped; {where}.")
    return head + body


def _quick_times(data: dict) -> str:
    """The ``--quick`` presets' wall times in this check (what a user waits for them), or nothing."""
    quick = [c for c in data.get("commands", []) if "--quick" in str(c.get("run", "")) and c.get("exit_code") == 0]
    if not quick:
        return ""
    return " The `--quick` presets in this run: " + "; ".join(f"`{c['run']}` {c['seconds']} s" for c in quick) + "."


def _one(e: dict) -> str:
    cmd = f"`{e['command']}`"
    if e["exit_code"] != 0:
        return f"{cmd} FAILED (exit code {e['exit_code']}) after {duration(e['wall_seconds'])}"
    text = f"{cmd} {duration(e['wall_seconds'])} wall, {e['cpu_seconds'] / 60:.2f} CPU-min"
    extra = []
    if "pipeline_seconds" in e:
        extra.append(f"the pipeline after the install {duration(e['pipeline_seconds'])}")
    if "pytest_summary" in e:
        extra.append(f"pytest: {e['pytest_summary']} in {duration(e['pytest_seconds'])}")
    if "test_run_cpu_minutes" in e:
        extra.append(f"CPU time of the test run {e['test_run_cpu_minutes']:.2f} CPU-min")
    return text + (f" ({'; '.join(extra)})" if extra else "")


def render_readme_timings(data: dict) -> str:
    """One paragraph: each command's wall and CPU time, what it printed about itself, where it was measured."""
    cmds = data["commands"]
    commits = sorted({str(e["commit"])[:10] for e in cmds})
    days = sorted({str(e["date"])[:10] for e in cmds})
    loads = [x for e in cmds for x in e["load_average_1min"]]
    installs = sorted({e["install"].split(":")[0] for e in cmds})
    install = {"fresh": "a fresh install (packages downloaded)",
               "reused": "packages reused from an existing environment, so the install step downloaded nothing"}
    return (f"Measured from a fresh clone at commit{'s' if len(commits) > 1 else ''} "
            f"{', '.join(f'`{c}`' for c in commits)} ({', '.join(days)}; {data['machine']['cores']} cores shared "
            f"with other jobs, load average {min(loads):g}–{max(loads):g}; no thread variable set; "
            f"{' / '.join(install.get(i, i) for i in installs)}): "
            + "; ".join(_one(e) for e in cmds) + ".")


def render_cartpole_table3(data: dict) -> str:
    """The draft's Table 3 on CartPole from ``scripts/cartpole_table3.py``'s JSON of each seed
    (``{path: content}``, seeds in path order): rows = test rewards, columns = training settings, cells
    "seed 0 / seed 1 / … (the draft's value)", median reward per step over the test episodes."""
    docs = [data[k] for k in sorted(data)]
    tests = list(docs[0]["draft_table3"])
    models = [m for m in docs[0]["results"] if all(m in d["results"] for d in docs)]
    labels = [docs[0]["results"][m]["label"].replace("S~", "S̃") for m in models]
    lines = ["| test \\ training | " + " | ".join(labels) + " |", "|---" * (len(models) + 1) + "|"]
    for t in tests:
        cells = [" / ".join(f"{d['results'][m]['tests'][t]['median_reward_per_step']:.3f}" for d in docs)
                 + f" ({docs[0]['draft_table3'][t][m]:.3f})" for m in models]
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    train = "; ".join(f"seed {d['seed']}: {sum(r['train_seconds'] for r in d['results'].values()) / 60:.0f} min"
                      for d in docs)
    cfg = json.loads(docs[0]["config"]) if isinstance(docs[0]["config"], str) else docs[0]["config"]
    lines += ["", f"Median reward per step over {cfg['episodes']} test episodes per cell; DQN {cfg['timesteps']:,} "
                  f"training steps per agent; training time of the {len(models)} agents ({train})."]
    return "\n".join(lines)
