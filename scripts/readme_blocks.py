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

__all__ = ["blocks", "shell_commands", "python_snippets", "toy", "bash_steps", "TOY"]

SKIP = re.compile(r"<!--\s*readme-check:\s*skip:?\s*(.*?)\s*-->")

TOY = {
    "python -m datagen": {"--runs": ("cap", 32), "--steps": ("cap", 20), "--plants": ("cap", 4)},
    "python -m diffusion train": {"--steps": ("div", 25)},
    "python -m diffusion sample": {"--steps": ("cap", 10), "--limit": ("cap", 64), "--count": ("cap", 16)},
    "python -m eval report": {"--episodes": ("cap", 2), "--plants": ("cap", 1), "--T": ("cap", 10),
                              "--samples": ("cap", 1), "--offline-windows": ("cap", 16)},
    "scripts/cartpole_table3.py": {"--timesteps": ("cap", 2000), "--episodes": ("cap", 2)},
    "scripts/study.py": {"--set train.steps=": ("div", 25)},
}
"""Toy sizes: per command, option -> ("cap", m): min(value, m); ("div", d): max(2, value // d) (training
steps keep their order, so a ``--resume`` to a larger step count still continues)."""

TOY_APPEND = {"python -m eval bench": "--quick", "bash scripts/demo.sh": "--quick",
              "scripts/study.py": "--plants 1 --episodes 2 --T 10 --set data.runs=32 --set data.plants=4 "
                                  "--set data.steps=20 --set ctl.samples=1 --work runs/readme_check_study"}
"""Toy: options added to a command that lacks them."""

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
        if prefix in code and extra.split()[0] not in code:
            code = code.rstrip() + " " + extra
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
    """Lines of the runner that ``scripts/readme_check.sh`` executes: ``step LINE COMMAND`` per command (a bash
    function it defines), a ``skipped`` line per skipped one."""
    out = []
    for c in commands:
        if c["skip"]:
            out.append(f"skipped {c['line']} {shlex.quote(c['readme'])} {shlex.quote(c['skip'])}")
        else:
            out.append(f"step {c['line']} {shlex.quote(c['run'])}")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("readme", nargs="?", default="README.md")
    p.add_argument("--size", choices=("toy", "full"), default="toy")
    p.add_argument("--bash", action="store_true", help="print the runner's step lines instead of JSON")
    args = p.parse_args()
    commands = shell_commands(Path(args.readme).read_text(), args.size)
    if not any(c["run"] for c in commands):
        raise SystemExit(f"error: no shell command found in {args.readme}")
    for line in bash_steps(commands) if args.bash else map(json.dumps, commands):
        print(line)


if __name__ == "__main__":
    main()
