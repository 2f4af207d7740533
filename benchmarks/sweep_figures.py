"""The sweep's figures over several sweeps: success, latency, training and messages against N.

``sheafpolicy sweep`` draws its figures from the cells of one invocation. Sweeps run in pieces
(one N, one graph at a time, as a shared machine allows) each write a ``results.json``; this joins
their rows, a cell (N, method, graph, maps) found in more than one file taken from the file with
the most seeds for it, and draws the figures of :func:`sheafpolicy.evaluate.sweep.write_figures`.

    .venv/bin/python benchmarks/sweep_figures.py benchmarks/results/sweep_relay_n_12k*.json \
        --out docs/images --prefix sweep_relay_n_12k_all_
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sheafpolicy.evaluate.sweep import write_figures


def joined_rows(paths: list[Path]) -> tuple[str, list[dict]]:
    """The task and the rows of the sweeps' ``results.json`` files, one row per cell (the most seeds)."""
    tasks, rows = set(), {}
    for path in paths:
        payload = json.loads(path.read_text())
        tasks.add(payload["task"])
        for row in payload["rows"]:
            cell = (row["n_arms"], row["method"], row["graph"], row["maps"])
            if cell not in rows or row["seeds"] > rows[cell]["seeds"]:
                rows[cell] = row
    if len(tasks) != 1:
        raise SystemExit(f"sweep_figures: the files hold sweeps of {len(tasks)} tasks ({sorted(tasks)}); give one task's")
    return tasks.pop(), [rows[c] for c in sorted(rows)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, nargs="+", help="results.json files of sheafpolicy sweep")
    parser.add_argument("--out", type=Path, required=True, help="the folder the figures go to")
    parser.add_argument("--prefix", default="", help="prefix of the figures' names (success.png -> <prefix>success.png)")
    args = parser.parse_args(argv)
    task, rows = joined_rows(args.results)
    for figure in write_figures(args.out, task, rows, args.prefix):
        print(figure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
