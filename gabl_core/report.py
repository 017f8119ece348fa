"""Readable tables for benchmarks and evaluations, plus the one-line JSON that --json asks for."""
from __future__ import annotations

import datetime
import json
import platform
import os
from typing import Any, Sequence


def machine() -> dict[str, Any]:
    """Where and when a figure was measured."""
    return {"date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"), "host": platform.node(),
            "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "python": platform.python_version()}


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1e-2 and v != 0 else f"{v:,.2f}"
    return str(v)


def table(rows: Sequence[dict[str, Any]], title: str | None = None, columns: Sequence[str] | None = None) -> str:
    """Rows of dicts -> an aligned text table."""
    if not rows:
        return (title + "\n" if title else "") + "(no rows)"
    columns = list(columns or dict.fromkeys(k for r in rows for k in r))
    cells = [[_fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    line = "  ".join(c.ljust(w) for c, w in zip(columns, widths))
    out = [title] if title else []
    out += [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(v.rjust(w) if v[:1].isdigit() or v[:1] == "-" else v.ljust(w)
                      for v, w in zip(row, widths)) for row in cells]
    return "\n".join(out)


def emit(result: dict[str, Any], text: str, as_json: bool) -> None:
    """Print the human table; with as_json, also the whole result as one JSON line, last."""
    print(text)
    if as_json:
        print(json.dumps({"machine": machine(), **result}, default=float))
