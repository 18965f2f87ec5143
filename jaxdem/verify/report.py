"""Plain-text and JSON reports of verification rows.

Contract: a *row* is a dict with at least ``test, quantity, simulated, reference,
rel_error, tolerance, passed`` (see :mod:`jaxdem.verify.benchmarks`).
:func:`format_table` returns an aligned table (one line per row, a header and a
summary line); :func:`write_json` writes the rows as a JSON list of objects.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

REQUIRED_KEYS = ("test", "quantity", "simulated", "reference", "rel_error", "tolerance", "passed")
_HEADER = ("test", "quantity", "simulated", "reference", "rel. error", "tolerance", "result")


def _num(x) -> str:
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:.6g}" if x == 0 or 1e-3 <= abs(x) < 1e6 else f"{x:.6e}"


def format_table(rows: Sequence[dict]) -> str:
    """Aligned plain-text table: test, quantity, simulated, reference, relative error,
    tolerance and pass/FAIL, followed by a summary line."""
    body = [
        (
            str(r["test"]),
            str(r["quantity"]),
            _num(r["simulated"]),
            _num(r["reference"]),
            f"{float(r['rel_error']):.2e}",
            f"{float(r['tolerance']):.1e}",
            "pass" if r["passed"] else "FAIL",
        )
        for r in rows
    ]
    table = [_HEADER, *body]
    widths = [max(len(line[k]) for line in table) for k in range(len(_HEADER))]
    right = {2, 3, 4, 5}

    def fmt(line):
        cells = [c.rjust(w) if k in right else c.ljust(w) for k, (c, w) in enumerate(zip(line, widths, strict=True))]
        return "  ".join(cells).rstrip()

    lines = [fmt(_HEADER), "  ".join("-" * w for w in widths)]
    lines += [fmt(line) for line in body]
    failed = sum(not r["passed"] for r in rows)
    lines.append(f"{len(rows)} checks, {len(rows) - failed} passed, {failed} failed")
    return "\n".join(lines)


def _jsonable(value):
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)  # JSON has no NaN / inf
    if hasattr(value, "item"):  # numpy scalars
        return _jsonable(value.item())
    return value


def write_json(rows: Sequence[dict], path) -> Path:
    """Write ``rows`` to ``path`` as a JSON list of objects (non-finite floats as strings)."""
    for r in rows:
        missing = [k for k in REQUIRED_KEYS if k not in r]
        if missing:
            raise KeyError(f"row {r.get('test')!r} lacks keys {missing}")
    path = Path(path)
    data = [{k: _jsonable(v) for k, v in r.items()} for r in rows]
    path.write_text(json.dumps(data, indent=1, ensure_ascii=False) + "\n")
    return path
