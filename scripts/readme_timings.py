"""How long README's two commands take from a fresh clone: writes ``data/readme_timings.json`` (issue 20).

    python scripts/readme_timings.py                       # demo.sh and test.sh, fresh clone, fresh install
    python scripts/readme_timings.py --reuse-venv .venv    # the clone's .venv reuses these packages (no download)
    python scripts/readme_timings.py --only test           # one of them (the other's entry is kept)
    python -m eval render                                  # README's paragraph from the JSON

The committed HEAD is cloned into a temporary folder and each command runs there as a user runs it: from a
shell without the virtual environment and with no thread variable (``OMP_NUM_THREADS`` and the like are
removed from the environment). Per command the JSON records the exit code, the wall time, the CPU time of the
command and every process it waited for (``os.wait4``), and what the command printed about itself: the demo's
``[demo] done in N s`` (the pipeline after the install) and the report path; pytest's summary line and the
``CPU time of the test run`` line of ``tests/conftest.py``. Also the commit, date, cores, load average before and
after, and whether the install was fresh or reused packages. A command that fails is recorded with its exit code
and the script exits 1.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
COMMANDS = {"demo": "bash scripts/demo.sh", "test": "bash scripts/test.sh"}
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS",
                    "VECLIB_MAXIMUM_THREADS", "TORCH_NUM_THREADS")


def user_environment() -> dict:
    """This environment as a fresh shell has it: no thread variables, no active virtual environment."""
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES and k != "VIRTUAL_ENV"}
    venv = os.environ.get("VIRTUAL_ENV")
    if venv:
        env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if not p.startswith(venv))
    return env


def run_timed(command: str, cwd: Path, log) -> dict:
    """Run ``command`` in ``cwd``; wall and CPU seconds (user + system of it and its waited-for children)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(["bash", "-c", command], cwd=cwd, env=user_environment(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, bufsize=1)
    lines = []
    for line in proc.stdout:
        log.write(line)
        log.flush()
        lines.append(line.rstrip("\n"))
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    return {"command": command, "exit_code": proc.returncode, "wall_seconds": round(wall, 1),
            "cpu_seconds": round(usage.ru_utime + usage.ru_stime, 1), "output_tail": lines[-15:], "_lines": lines}


def parse_demo(lines: list[str]) -> dict:
    out = {}
    for ln in lines:
        m = re.search(r"\[demo\] done in ([\d.]+) s", ln)
        if m:
            out["pipeline_seconds"] = float(m.group(1))
        if ln.strip().endswith("report.html"):
            out["report"] = ln.strip()
    return out


def parse_pytest(lines: list[str]) -> dict:
    out = {}
    for ln in lines:
        m = re.search(r"^=+ (.*\b(?:passed|failed|error|errors|skipped|deselected)\b.*?) in ([\d.]+)s", ln)
        if m:
            out["pytest_summary"], out["pytest_seconds"] = m.group(1), float(m.group(2))
        m = re.search(r"CPU time of the test run: ([\d.]+) CPU-min", ln)
        if m:
            out["test_run_cpu_minutes"] = float(m.group(1))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--only", default="demo,test", help="comma-separated: demo, test")
    p.add_argument("--reuse-venv", default=None, metavar="PATH",
                   help="a virtual environment whose packages the clone's .venv reuses (a .pth file): no download; "
                        "the install step then only checks what is installed")
    p.add_argument("--out", default=str(ROOT / "data" / "readme_timings.json"))
    p.add_argument("--keep", action="store_true", help="keep the temporary clone")
    args = p.parse_args(argv)
    names = [n for n in args.only.split(",") if n]
    bad = [n for n in names if n not in COMMANDS]
    if bad or not names:
        print(f"error: --only takes {', '.join(COMMANDS)}, got {args.only!r}", file=sys.stderr)
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="readme_timings."))
    clone = tmp / "clone"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    commit = subprocess.run(["git", "-C", str(clone), "rev-parse", "HEAD"], capture_output=True, text=True,
                            check=True).stdout.strip()
    install = "fresh: scripts/setup.sh installs every package into the clone's .venv"
    if args.reuse_venv:
        ref = Path(args.reuse_venv).resolve()
        subprocess.run([sys.executable, "-m", "venv", str(clone / ".venv")], check=True)
        get = "import sysconfig; print(sysconfig.get_paths()['purelib'])"
        site_ref = subprocess.run([str(ref / "bin" / "python"), "-c", get], capture_output=True, text=True,
                                  check=True).stdout.strip()
        site_new = subprocess.run([str(clone / ".venv" / "bin" / "python"), "-c", get], capture_output=True,
                                  text=True, check=True).stdout.strip()
        Path(site_new, "_readme_timings_reuse.pth").write_text(site_ref + "\n")
        install = f"reused: the clone's .venv reads the packages of {ref} (nothing downloaded)"
    out = Path(args.out)
    old = json.loads(out.read_text()) if out.is_file() else {}
    entries = {e["name"]: e for e in old.get("commands", []) if e.get("name") in COMMANDS}
    rc = 0
    log_path = tmp / "output.log"
    with open(log_path, "w") as log:
        for name in names:
            load0 = os.getloadavg()[0]
            print(f"--- {COMMANDS[name]} in {clone}", flush=True)
            r = run_timed(COMMANDS[name], clone, log)
            r.update(parse_demo(r["_lines"]) if name == "demo" else parse_pytest(r["_lines"]))
            del r["_lines"]
            r.update(name=name, commit=commit, date=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                     install=install, load_average_1min=[round(load0, 1), round(os.getloadavg()[0], 1)])
            entries[name] = r
            print(f"    exit {r['exit_code']}, {r['wall_seconds']:.4g} s wall, {r['cpu_seconds']:.4g} CPU-s", flush=True)
            rc = rc or (1 if r["exit_code"] else 0)
    data = {
        "what": "README's two commands timed from a fresh clone by scripts/readme_timings.py",
        "machine": {"cores": os.cpu_count(), "platform": platform.platform()},
        "thread_variables_removed": list(THREAD_VARIABLES),
        "commands": [entries[n] for n in COMMANDS if n in entries],
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    tmp_out.write_text(json.dumps(data, indent=1, ensure_ascii=False) + "\n")
    os.replace(tmp_out, out)
    print(f"wrote {out}; log {log_path}")
    if not args.keep and rc == 0:
        shutil.rmtree(tmp, ignore_errors=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
