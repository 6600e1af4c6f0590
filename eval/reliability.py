"""README "Reliability": the table of every bad input and fault, with what the user sees and the exit code.

    from eval.reliability import render_reliability
    text = render_reliability(json.load(open("data/reliability.json")))

The data is generated from the test tables themselves (``tests/test_bad_input.py::ROWS`` and
``tests/test_faults.py::FAULTS``, which assert each exit code and message), by
``.venv/bin/python tests/test_bad_input.py``: it writes ``data/reliability.json`` and the README block between
``<!-- BEGIN rendered:reliability -->`` and ``<!-- END rendered:reliability -->``.
"""

from __future__ import annotations

__all__ = ["render_reliability"]


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|")


def render_reliability(data: dict) -> str:
    """Markdown: a readings line, the bad-input table (exit code 2) and the fault table (exit codes 1, 2, 130,
    143, or killed), from ``{"bad_input": [...], "faults": [...]}`` rows with ``problem``/``fault``,
    ``command``, ``code``, ``message``."""
    bad, faults = data["bad_input"], data["faults"]
    codes = sorted({r["code"] for r in bad})
    by_command: dict[str, int] = {}
    for r in bad:
        by_command[r["command"]] = by_command.get(r["command"], 0) + 1
    counts = ", ".join(f"{n} `{c}`" for c, n in by_command.items())
    out = [f"{len(bad)} bad inputs ({counts}) and {len(faults)} faults, each asserted by a test; every bad input "
           f"exits {' / '.join(map(str, codes))} with one `error:` line and changes no file.", "",
           "| bad input | command | what the user sees (one stderr line) | exit |", "|---|---|---|---|"]
    for r in bad:
        out.append(f"| {_cell(r['problem'])} | `{r['command']}` | `error: …{_cell(r['message'])}…` | {r['code']} |")
    out += ["", "| fault | command | what the user sees | exit | what is kept |", "|---|---|---|---|---|"]
    for f in faults:
        code = f"killed ({-f['code']})" if f["code"] < 0 else str(f["code"])
        seen = f"`…{_cell(f['message'])}…`" if f["message"] else "nothing (killed)"
        out.append(f"| {_cell(f['fault'])} | `{f['command']}` | {seen} | {code} | {_cell(f['keeps'])} |")
    return "\n".join(out)
