"""Readable tables for benchmarks and evaluations, plus the one-line JSON that --json asks for."""
from __future__ import annotations

import datetime
import json
import math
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


def _finite(v: Any) -> Any:
    """v with every NaN or infinite float as None: JSON has no NaN, and a strict reader (jq, JavaScript,
    Python's json with parse_constant) refuses the `NaN` that json.dumps writes by default."""
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    return v


def _scalar(o: Any) -> Any:
    """json.dumps' fallback: numpy arrays and scalars as lists and numbers, anything else as a float."""
    return _finite(o.tolist() if hasattr(o, "tolist") else float(o))


def dumps(obj: Any, indent: int | None = None) -> str:
    """Strict JSON (RFC 8259): a non-finite number is written as null ("no value"), never as NaN."""
    return json.dumps(_finite(obj), default=_scalar, allow_nan=False, indent=indent)


def emit(result: dict[str, Any], text: str, as_json: bool) -> None:
    """Print the human table; with as_json, also the whole result as one JSON line, last (strict JSON:
    NaN and inf are null)."""
    print(text)
    if as_json:
        print(dumps({"machine": machine(), **result}))
