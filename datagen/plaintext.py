"""Plain-text tables for the terminal: what the bench commands print (the README's tables are markdown,
rendered by ``python -m eval render``)."""

from __future__ import annotations

__all__ = ["format_table"]


def format_table(rows: list[dict]) -> str:
    """A plain-text table of flat dicts (union of their keys as columns, in first-seen order)."""
    if not rows:
        return "(no rows)"
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        if isinstance(v, (list, tuple)):  # repeats: each number to 4 significant digits too (issue 20)
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return "" if v is None else str(v)

    cells = [[fmt(r.get(c)) for c in cols] for r in rows]
    width = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, width)), "  ".join("-" * w for w in width)]
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, width)) for row in cells]
    return "\n".join(lines)
