"""The code blocks of README.md: shell commands for ``scripts/readme_check.sh``, Python snippets for
``tests/test_readme.py``.

    python scripts/readme_blocks.py README.md --size toy     # one JSON object per shell command, in order

Blocks are fenced (```bash, ```python) or indented by four spaces; an indented block is Python when its
first line starts with ``from `` or ``import ``, shell otherwise. A shell line holding ``...`` or ``…`` is a
synopsis, not a command, and is skipped; so is every block right after a ``<!-- readme-check: skip: why -->``
line. Lines ending in ``\\`` are joined with the next.

``--size toy`` rewrites size options (``TOY`` below) so the whole walkthrough runs in minutes; ``full`` runs
each command as written.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
from pathlib import Path

__all__ = ["blocks", "shell_commands", "python_snippets", "toy", "bash_steps", "result", "TOY"]

SKIP = re.compile(r"<!--\s*readme-check:\s*skip:?\s*(.*?)\s*-->")

TOY = {
    "python -m datagen": {"--runs": ("cap", 32), "--steps": ("cap", 20), "--plants": ("cap", 4)},
    "python -m diffusion train": {"--steps": ("div", 25)},
    "python -m diffusion sample": {"--steps": ("cap", 10), "--limit": ("cap", 64), "--count": ("cap", 16)},
    "python -m eval report": {"--episodes": ("cap", 2), "--plants": ("cap", 1), "--T": ("cap", 10),
                              "--samples": ("cap", 1), "--offline-windows": ("cap", 16)},
    "python -m diffusion distill": {"--steps": ("div", 100)},
    "python -m eval.plant_switch": {"--plants": ("cap", 2), "--episodes": ("cap", 2), "--train-steps": ("div", 25)},
    "scripts/random_family.py": {"--steps": ("div", 25)},
    "scripts/cartpole_table3.py": {"--timesteps": ("cap", 2000), "--episodes": ("cap", 2)},
}
"""Toy sizes: per command, option -> ("cap", m): min(value, m); ("div", d): max(2, value // d) (training
steps keep their order, so a ``--resume`` to a larger step count still continues)."""

TOY_APPEND = {"python -m eval bench": "--quick", "bash scripts/demo.sh": "--quick",
              "python -m diffusion distill": "--pool 64 --val-windows 16 --batch-size 16 --teacher-samples 1 --teacher-steps 2",
              "python -m eval.plant_switch": "--topologies independent --switches redraw --work runs/readme_check_switch",
              "scripts/random_family.py": "--plants 1 --episodes 2 --work runs/readme_check_random"}
"""Toy: options added to a command, each only where the command lacks it (not to a ``--resume``, ``--merge`` or
``--render`` line, which takes its settings from what it continues or reads)."""

TOY_APPEND_UNLESS = ("--resume", "--merge", "--render")

TOY_REPLACE = {"bash scripts/test.sh": "bash scripts/test.sh -q tests/test_schema.py"}
"""Toy: the whole test suite is CI's job; here only the install and a first test file."""


def blocks(text: str) -> list[dict]:
    """Every code block: ``{"kind": "shell"|"python", "lines": [...], "line": first line number, "skip": why|None}``."""
    lines = text.splitlines()
    out, i, skip = [], 0, None
    while i < len(lines):
        ln = lines[i]
        m = SKIP.search(ln)
        if m:
            skip = m.group(1) or "marked skip"
            i += 1
            continue
        if ln.startswith("```"):
            lang = ln[3:].strip().lower()
            j = i + 1
            while j < len(lines) and not lines[j].startswith("```"):
                j += 1
            kind = "python" if lang in ("python", "py") else "shell" if lang in ("bash", "sh", "shell", "console") else None
            if kind:
                out.append({"kind": kind, "lines": lines[i + 1:j], "line": i + 2, "skip": skip})
            skip, i = None, j + 1
            continue
        if ln.startswith("    ") and ln.strip() and (i == 0 or not lines[i - 1].strip() or SKIP.search(lines[i - 1])):
            j = i
            while j < len(lines) and (lines[j].startswith("    ") or not lines[j].strip()):
                j += 1
            body = [x[4:] for x in lines[i:j]]
            while body and not body[-1].strip():
                body.pop()
            kind = "python" if re.match(r"(from|import)\s", body[0]) else "shell"
            out.append({"kind": kind, "lines": body, "line": i + 1, "skip": skip})
            skip, i = None, j
            continue
        if ln.strip():
            skip = None if not SKIP.search(ln) else skip
        i += 1
    return out


def _joined(lines: list[str]) -> list[str]:
    cmds, cur = [], ""
    for ln in lines:
        if ln.rstrip().endswith("\\"):
            cur += ln.rstrip()[:-1].rstrip() + " "
            continue
        cur += ln.strip()
        if cur.strip():
            cmds.append(re.sub(r"\s+", " ", cur.strip()))
        cur = ""
    return cmds


def toy(command: str) -> str:
    """``command`` at toy size (see ``TOY``, ``TOY_APPEND``, ``TOY_REPLACE``)."""
    code, _, comment = command.partition(" #")
    for prefix, new in TOY_REPLACE.items():
        if code.strip() == prefix:
            return new
    for prefix, opts in TOY.items():
        if prefix not in code:
            continue
        for opt, (how, v) in opts.items():
            def size(m, how=how, v=v, opt=opt):
                n = int(m.group(1))
                n = min(n, v) if how == "cap" else max(2, n // v)
                return f"{opt}{n}" if opt.endswith("=") else f"{opt} {n}"
            code = re.sub(rf"{re.escape(opt)}{'' if opt.endswith('=') else r'[ ]+'}(\d+)\b", size, code)
    for prefix, extra in TOY_APPEND.items():
        if prefix not in code or any(u in code for u in TOY_APPEND_UNLESS):
            continue
        for group in re.findall(r"--\S+(?:\s+(?!--)\S+)*", extra):  # each option with its values
            if not re.search(rf"(?<!\S){re.escape(group.split()[0])}(?!\S)", code):
                code = code.rstrip() + " " + group
    return code.rstrip()


def shell_commands(text: str, size: str = "toy") -> list[dict]:
    """The shell commands of README ``text`` in order: ``{"line", "readme", "run", "skip"}`` (``run`` is what
    executes; ``skip`` says why a command is not run)."""
    out = []
    for b in blocks(text):
        if b["kind"] != "shell":
            continue
        for cmd in _joined(b["lines"]):
            skip = b["skip"] or ("synopsis (holds '...')" if ("..." in cmd or "…" in cmd) else None)
            out.append({"line": b["line"], "readme": cmd, "run": None if skip else (toy(cmd) if size == "toy" else cmd),
                        "skip": skip})
    return out


def python_snippets(text: str) -> list[dict]:
    """The Python blocks of README ``text``: ``{"line", "code", "skip"}``."""
    return [{"line": b["line"], "code": "\n".join(b["lines"]) + "\n", "skip": b["skip"]}
            for b in blocks(text) if b["kind"] == "python"]


def bash_steps(commands: list[dict]) -> list[str]:
    """Lines of the runner that ``scripts/readme_check.sh`` executes: ``step LINE COMMAND README_TEXT`` per
    command (a bash function it defines; COMMAND is what runs, README_TEXT the command as README writes it), a
    ``skipped LINE README_TEXT WHY`` line per skipped one."""
    out = []
    for c in commands:
        if c["skip"]:
            out.append(f"skipped {c['line']} {shlex.quote(c['readme'])} {shlex.quote(c['skip'])}")
        else:
            out.append(f"step {c['line']} {shlex.quote(c['run'])} {shlex.quote(c['readme'])}")
    return out


def result(tsv: str, *, commit: str, size: str, seconds: int, exit_code: int, venv: str, planned: int,
           incomplete: str = "") -> dict:
    """The JSON record of one ``scripts/readme_check.sh`` run from its per-command TSV lines
    (``rc, seconds, line, run, readme`` for a command that ran; ``skip, -, line, -, readme, why`` for a skipped one).

    ``not_reached`` counts the commands after the first failure (the check stops there), or after the last one
    that ran when the check was stopped before its end (``incomplete`` says why; the result is then
    ``"incomplete"``, neither pass nor fail)."""
    import os
    import platform
    import time

    commands = []
    for row in Path(tsv).read_text().splitlines():
        f = row.split("\t")
        if f[0] == "skip":
            commands.append({"line": int(f[2]), "readme": f[4], "skipped": f[5] if len(f) > 5 else "marked skip"})
        else:
            commands.append({"line": int(f[2]), "readme": f[4] if len(f) > 4 else f[3], "run": f[3],
                             "exit_code": int(f[0]), "seconds": int(f[1])})
    ran = [c for c in commands if "exit_code" in c]
    failed = [c for c in ran if c["exit_code"] != 0]
    ok = len(ran) - len(failed)
    passed = exit_code == 0 and not failed and ok > 0
    return {
        "what": "bash scripts/readme_check.sh: every shell command of README.md, in order, in a fresh clone",
        "commit": commit, "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "size": size,
        "result": ("incomplete" if incomplete and not failed else "pass" if passed else "fail"),
        "incomplete": incomplete or None, "exit_code": exit_code, "wall_seconds": seconds,
        "commands_ok": ok, "commands_failed": len(failed), "commands_skipped": len(commands) - len(ran),
        "commands_not_reached": max(0, planned - len(commands)),
        "first_failure": ({k: failed[0][k] for k in ("line", "readme", "exit_code")} if failed else None),
        "machine": {"cores": os.cpu_count(), "platform": platform.platform(),
                    "load_average_1min_at_end": round(os.getloadavg()[0], 1),
                    "venv_reused_from": venv or None},
        "commands": commands,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("readme", nargs="?", default="README.md")
    p.add_argument("--size", choices=("toy", "full"), default="toy")
    p.add_argument("--bash", action="store_true", help="print the runner's step lines instead of JSON")
    p.add_argument("--result", metavar="TSV", help="(scripts/readme_check.sh) write the JSON record of a run to --out")
    p.add_argument("--commit"), p.add_argument("--seconds", type=int), p.add_argument("--exit-code", type=int)
    p.add_argument("--venv", default=""), p.add_argument("--planned", type=int, default=0), p.add_argument("--out")
    p.add_argument("--incomplete", default="", help="why the check was stopped before its end (by hand)")
    args = p.parse_args()
    if args.result:
        import os

        rec = result(args.result, commit=args.commit, size=args.size, seconds=args.seconds,
                     exit_code=args.exit_code, venv=args.venv, planned=args.planned, incomplete=args.incomplete)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(rec, indent=1, ensure_ascii=False) + "\n")
        os.replace(tmp, out)
        print(f"wrote {out}: {rec['result']}, {rec['commands_ok']} ok, {rec['commands_failed']} failed, "
              f"{rec['commands_skipped']} skipped, {rec['commands_not_reached']} not reached")
        raise SystemExit(0 if rec["result"] == "pass" else 1)
    commands = shell_commands(Path(args.readme).read_text(), args.size)
    if not any(c["run"] for c in commands):
        raise SystemExit(f"error: no shell command found in {args.readme}")
    for line in bash_steps(commands) if args.bash else map(json.dumps, commands):
        print(line)


if __name__ == "__main__":
    main()
