"""Per-episode rows -> CSV, a summary (mean +- std, outcome counts) and plain-text tables."""

from __future__ import annotations

import csv
import io
import math
from collections import Counter
from pathlib import Path
from typing import Any

from sheafpolicy.train.checkpoint import atomic_write_text

__all__ = ["METRIC_LABELS", "format_table", "mean_std", "summarize", "write_csv"]

#: metric -> (label, shown as a percentage); the tables show the ones the task reports, in this order.
METRIC_LABELS = {
    "success": ("success rate", True),
    "pos_err": ("final position error (m)", False),
    "yaw_err": ("final yaw error (rad)", False),
    "max_yaw_err": ("max yaw error (rad)", False),
    "coverage": ("goal coverage", False),
    "in_pot": ("beans in the pot", False),
    "spilled": ("beans spilled", False),
    "rest_err": ("distance from rest (m)", False),
    "max_tilt": ("max tilt of the plate / pot (rad)", False),
    "lift": ("pot lift (m)", False),
    "arm_collision": ("arm-arm collisions", True),
    "steps": ("episode length (steps)", False),
}

#: columns that identify an episode rather than measure it.
BOOKKEEPING = ("episode", "seed")


def write_csv(rows: list[dict[str, Any]], path: str | Path) -> None:
    """Write rows (union of their keys as columns, first-seen order) atomically."""
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(Path(path), buffer.getvalue())


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample std (``n - 1``; 0 for one value)."""
    mean = sum(values) / len(values)
    var = sum((v - mean) ** 2 for v in values) / max(1, len(values) - 1)
    return mean, math.sqrt(var)


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """``{"episodes": n, "<metric>_mean": m, "<metric>_std": s, ..., "outcomes": {class: count}}``.

    Every numeric or boolean column (the env's metrics, ``steps``) is a metric; std is the sample std.
    """
    if not rows:
        raise ValueError("no episodes to summarise")
    summary: dict[str, Any] = {"episodes": len(rows)}
    metrics = [k for k, v in rows[0].items() if isinstance(v, (bool, int, float)) and k not in BOOKKEEPING]
    for metric in metrics:
        values = [float(r[metric]) for r in rows if metric in r]
        summary[f"{metric}_mean"], summary[f"{metric}_std"] = mean_std(values)
    summary["outcomes"] = dict(sorted(Counter(str(r["outcome"]) for r in rows).items()))
    return summary


def format_table(header: list[str], rows: list[list[Any]]) -> str:
    """A left-aligned plain-text table with a rule under the header."""
    cells = [[str(c) for c in header]] + [[f"{c:.3f}" if isinstance(c, float) else str(c) for c in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
