"""The sweep's figures over several sweeps: success, latency, training, messages and hand-offs against N.

``sheafpolicy sweep`` draws its figures from the cells of one invocation. Sweeps run in pieces
(one N, one graph or one ``--first-seed`` at a time, as a shared machine allows) each write a
``results.json``; this joins their rows (:func:`sheafpolicy.evaluate.sweep.join_results`: a cell's
rows over disjoint seeds pooled, of overlapping ones the one with the most seeds) and draws the
figures of :func:`sheafpolicy.evaluate.sweep.write_figures`. A cell whose rows were run
differently (:func:`sheafpolicy.evaluate.sweep.run_setup`: another budget, or an ablation's
override) is refused: leave such sweeps out, or draw them apart.

    .venv/bin/python benchmarks/sweep_figures.py benchmarks/results/sweep_relay_n_12k*.json \
        --out docs/images --prefix sweep_relay_n_12k_all_
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sheafpolicy.evaluate.sweep import join_results, write_figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, nargs="+", help="results.json files of sheafpolicy sweep")
    parser.add_argument("--out", type=Path, required=True, help="the folder the figures go to")
    parser.add_argument("--prefix", default="", help="prefix of the figures' names (success.png -> <prefix>success.png)")
    args = parser.parse_args(argv)
    try:
        task, rows = join_results([json.loads(path.read_text()) for path in args.results])
    except ValueError as exc:
        raise SystemExit(f"sweep_figures: {exc}") from None
    for figure in write_figures(args.out, task, rows, args.prefix):
        print(figure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
