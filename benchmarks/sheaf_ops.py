r"""Benchmark: sheaf Laplacian apply ``y = L x``, forward + backward, with learnable maps.

Every timed step rebuilds the maps from their parameters (``maps="general"``, ``init="random"``),
applies ``L`` to ``x: [N, d]`` and back-propagates ``<y, g>`` (``g`` fixed and random) into the map
parameters and ``x``. The build of ``L`` therefore counts. Methods:

- ``matrix_free``: :meth:`CellularSheaf.laplacian` (gather + einsum + ``index_add``).
- ``assembled_spmm``: :meth:`CellularSheaf.laplacian_matrix` (sparse COO assembly + coalesce)
  each step, then ``torch.sparse.mm``.
- ``assembled_gather``: the same assembly, then ``index_add(rows, values * x[cols])`` on the
  coalesced matrix (``torch.sparse.mm``'s backward forms a dense ``[N d, N d]`` product).
- ``nsd_spmm``: the Neural Sheaf Diffusion approach: COO block indices built once (vectorised);
  per step only the values (diagonal blocks :math:`\sum F^\top F`, off-diagonal blocks
  :math:`-F_u^\top F_v` and their transposes) and an uncoalesced spmm
  ``y = index_add(rows, values * x[cols])`` (what ``torch_sparse.spmm`` computes).
- ``dense``: the dense ``[N d, N d]`` matrix assembled each step, then a mat-vec (``N <= 1000``).

Random graphs: ``E = 5N`` unique random pairs (mean degree 10), drawn without a loop over edges.
Each case runs in a forked process, so its peak memory is its own: the reported
``peak_rss_mb`` is that process's ``ru_maxrss`` (resident set, all allocations, torch's included)
minus its resident set when it started (the imported libraries). Cases whose estimated working
set exceeds the memory budget are skipped and say so.

Run: ``.venv/bin/python benchmarks/sheaf_ops.py`` (writes ``benchmarks/results/sheaf_ops.json``
and ``benchmarks/results/sheaf_ops.md``; docs/benchmarks.md quotes the table).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import resource
import statistics
import time
from pathlib import Path

import torch
from tqdm import tqdm

from sheafpolicy.graph import AgentGraph
from sheafpolicy.sheaf import CellularSheaf
from sheafpolicy.sheaf.operators import degree_blocks
from sheafpolicy.train.checkpoint import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("matrix_free", "assembled_spmm", "assembled_gather", "nsd_spmm", "dense")
SIZES = (100, 1_000, 10_000, 100_000)
DIMS = (4, 16, 64)
REPEATS = {100: 15, 1_000: 9, 10_000: 5, 100_000: 3}
DENSE_MAX_NODES = 1_000
#: timed steps stop once they add up to this many seconds (at least one after the warm-up).
CASE_TIME_CAP_S = 5.0
#: assembled-matrix cases whose estimated step time is over this are skipped (to keep the run ~10 min).
STEP_TIME_LIMIT_S = 60.0
#: measured on the benchmark machine (N=1000, d=16), per stored entry of L: assembly + coalesce +
#: ``torch.sparse.mm`` + backward, and assembly + coalesce + gather spmm + backward.
SECONDS_PER_NNZ = {"assembled_spmm": 2.3e-6, "assembled_gather": 1.0e-6}
MEAN_DEGREE = 10
GIB = 2**30


# ------------------------------------------------------------------------ inputs
def random_graph(num_nodes: int, seed: int = 0) -> AgentGraph:
    """``E = MEAN_DEGREE * N / 2`` unique random pairs ``u < v``, sampled vectorised."""
    num_edges = MEAN_DEGREE * num_nodes // 2
    if num_edges > num_nodes * (num_nodes - 1) // 2:
        raise ValueError(f"random_graph: {num_edges} edges do not fit on {num_nodes} nodes")
    generator = torch.Generator().manual_seed(seed)
    keys = torch.empty(0, dtype=torch.long)
    while keys.numel() < num_edges:  # rarely more than one round: duplicates are few
        pairs = torch.randint(num_nodes, (2, 2 * num_edges), generator=generator)
        pairs = pairs[:, pairs[0] != pairs[1]]
        lo, hi = pairs.min(0).values, pairs.max(0).values
        keys = torch.unique(torch.cat([keys, lo * num_nodes + hi]))
    keys = keys[torch.randperm(keys.numel(), generator=generator)[:num_edges]]
    return AgentGraph(torch.stack([keys // num_nodes, keys % num_nodes]), num_nodes=num_nodes)


def block_indices(edges: torch.Tensor, num_nodes: int, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat COO ``(rows, cols)`` of the blocks ``[diag (N), (u, v) (E), (v, u) (E)]``, each ``d x d``
    row-major: NSD's one-time index set-up, vectorised. Lengths ``(N + 2E) d^2``."""
    nodes = torch.arange(num_nodes)
    block_rows = torch.cat([nodes, edges[0], edges[1]])
    block_cols = torch.cat([nodes, edges[1], edges[0]])
    offset = torch.arange(dim)
    rows = (block_rows[:, None, None] * dim + offset[None, :, None]).expand(-1, dim, dim)
    cols = (block_cols[:, None, None] * dim + offset[None, None, :]).expand(-1, dim, dim)
    return rows.reshape(-1), cols.reshape(-1)


def gather_spmm(matrix: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``matrix @ x.flatten()`` for a coalesced COO matrix, as ``index_add(rows, values * x[cols])``:
    its backward stays sparse (``torch.sparse.mm``'s backward forms the dense ``grad x^T`` first)."""
    rows, cols = matrix.indices()
    flat = x.reshape(-1)
    return flat.new_zeros(flat.numel()).index_add(0, rows, matrix.values() * flat[cols]).reshape(x.shape)


# ------------------------------------------------------------------ the methods
def make_step(method: str, sheaf: CellularSheaf, x: torch.Tensor):
    """A closure ``() -> y`` for one method (forward only; the caller back-propagates)."""
    n, d = x.shape
    edges = sheaf.edges
    if method == "matrix_free":
        return lambda: sheaf.laplacian(x)
    if method == "assembled_spmm":
        return lambda: torch.sparse.mm(sheaf.laplacian_matrix(), x.reshape(-1, 1)).reshape(n, d)
    if method == "assembled_gather":
        return lambda: gather_spmm(sheaf.laplacian_matrix(), x)
    if method == "nsd_spmm":
        rows, cols = block_indices(edges, n, d)

        def nsd() -> torch.Tensor:
            maps = sheaf.maps()
            off = -maps[0].transpose(-1, -2) @ maps[1]
            values = torch.cat([degree_blocks(edges, maps, n, d, maps[0]), off, off.transpose(-1, -2)]).reshape(-1)
            flat = x.reshape(-1)
            return flat.new_zeros(n * d).index_add(0, rows, values * flat[cols]).reshape(n, d)

        return nsd
    if method == "dense":
        nodes = torch.arange(n)

        def dense() -> torch.Tensor:
            maps = sheaf.maps()
            off = -maps[0].transpose(-1, -2) @ maps[1]
            blocks = x.new_zeros(n, n, d, d)
            blocks = blocks.index_put((nodes, nodes), degree_blocks(edges, maps, n, d, maps[0]))
            blocks = blocks.index_put((edges[0], edges[1]), off).index_put((edges[1], edges[0]), off.transpose(-1, -2))
            matrix = blocks.permute(0, 2, 1, 3).reshape(n * d, n * d)
            return (matrix @ x.reshape(-1)).reshape(n, d)

        return dense
    raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")


def estimate_bytes(method: str, num_nodes: int, dim: int) -> float:
    """Rough peak working set (bytes, float32) of one forward + backward step."""
    num_edges = MEAN_DEGREE * num_nodes // 2
    maps = 2 * num_edges * dim * dim  # entries of [2, E, d, d]
    nnz = (num_nodes + 2 * num_edges) * dim * dim  # stored entries of L
    library_maps = 25 * maps  # parameter, grad, bool mask, masked copy, einsum map-grads
    per_method = {
        "matrix_free": library_maps,
        # + the dense [Nd, Nd] product grad_y x^T that torch.sparse.mm's backward forms before masking it
        "assembled_spmm": library_maps + 70 * nnz + 8 * (num_nodes * dim) ** 2,
        "assembled_gather": library_maps + 70 * nnz,  # int64 indices, keep-mask, coalesce sort, grads
        "nsd_spmm": library_maps + 40 * nnz,  # int64 rows/cols once, values, gather, product, grads
        "dense": library_maps + 20 * (num_nodes * dim) ** 2,
    }
    return float(per_method[method])


# --------------------------------------------------------------------- one case
def _current_rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def run_case(method: str, num_nodes: int, dim: int, repeats: int, threads: int, seed: int) -> dict:
    """Times ``repeats`` forward + backward steps (after one warm-up); checks ``y`` against the
    matrix-free reference."""
    start_rss = _current_rss_bytes()
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    graph = random_graph(num_nodes, seed)
    sheaf = CellularSheaf(graph, dim, maps="general", init="random")
    x = torch.randn(num_nodes, dim, requires_grad=True)
    probe = torch.randn(num_nodes, dim)
    setup_start = time.perf_counter()
    step = make_step(method, sheaf, x)
    setup_s = time.perf_counter() - setup_start
    with torch.no_grad():
        error = float((step() - sheaf.laplacian(x)).abs().max())
    params = [x, *sheaf.maps.parameters()]
    times = []
    while len(times) < repeats + 1 and (len(times) < 2 or sum(times[1:]) < CASE_TIME_CAP_S):
        for p in params:
            p.grad = None
        begin = time.perf_counter()
        (step() * probe).sum().backward()
        times.append(time.perf_counter() - begin)
    if any(p.grad is None for p in params):
        raise RuntimeError(f"{method}: backward did not reach every parameter")
    warmup_ms, times = 1e3 * times[0], times[1:]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {
        "status": "ok",
        "num_edges": graph.num_edges,
        "median_ms": 1e3 * statistics.median(times),
        "min_ms": 1e3 * min(times),
        "max_ms": 1e3 * max(times),
        "repeats": len(times),
        "warmup_ms": warmup_ms,
        "index_setup_ms": 1e3 * setup_s,
        "peak_rss_mb": (peak - start_rss) / 2**20,
        "max_abs_error_vs_matrix_free": error,
    }


def _child(queue, *args) -> None:
    try:
        queue.put(run_case(*args))
    except Exception as exc:  # reported in the results instead of stopping the sweep
        queue.put({"status": f"failed ({type(exc).__name__}: {exc})"})


def run_isolated(method: str, num_nodes: int, dim: int, repeats: int, threads: int, seed: int) -> dict:
    """:func:`run_case` in a forked process (its own peak RSS; an out-of-memory kill is reported)."""
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    process = context.Process(target=_child, args=(queue, method, num_nodes, dim, repeats, threads, seed))
    process.start()
    process.join()
    if not queue.empty():
        return queue.get()
    return {"status": f"failed (process exited with code {process.exitcode})"}


# ----------------------------------------------------------------------- report
def machine(threads: int) -> dict:
    model = "unknown"
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    with open("/proc/meminfo") as f:
        mem_kb = int(next(line for line in f if line.startswith("MemTotal")).split()[1])
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "memory_gb": round(mem_kb / 2**20, 1),
        "gpu": "none",
        "torch": torch.__version__,
        "torch_threads": threads,
        "python": platform.python_version(),
        "shared": "the 2 cores are shared with other agents' jobs; medians over repeats",
    }


def _cell(result: dict | None) -> str:
    if result is None:
        return "-"
    if result["status"] != "ok":
        return result["status"]
    runs = "" if result["repeats"] > 2 else f" ({result['repeats']} run{'s' if result['repeats'] > 1 else ''})"
    return f"{result['median_ms']:.3g} ms{runs} / {result['peak_rss_mb']:.0f} MB"


def _speedup(results: dict, baseline: str) -> str:
    """``median(baseline) / median(matrix_free)`` as text, ``-`` when either did not run."""
    mf, other = results.get("matrix_free"), results.get(baseline)
    if mf and other and mf["status"] == other["status"] == "ok":
        return f"{other['median_ms'] / mf['median_ms']:.1f}x"
    return "-"


def markdown(report: dict) -> str:
    lines = [
        "## Sheaf Laplacian apply, forward + backward (learnable maps rebuilt every step)",
        "",
        f"Machine: {report['machine']['cpu']}, {report['machine']['cores']} cores (shared with other jobs), "
        f"{report['machine']['memory_gb']} GB RAM, no GPU; torch {report['machine']['torch']}, "
        f"{report['machine']['torch_threads']} thread(s). Date: {report['date']}.",
        "",
        f"Command: `{report['command']}`",
        "",
        "Each cell: median time of one step (maps from parameters, `y = L x`, `<y, g>.backward()` into the",
        "maps and `x`), over up to 15/9/5/3 steps for N = 100/1k/10k/100k after a warm-up step (timed",
        f"steps stop after {CASE_TIME_CAP_S:.0f} s, so slow cases show their run count)",
        "/ peak resident memory of the case's own process above its start (torch allocations",
        "included; from `ru_maxrss` of a forked process per case). Graphs: `E = 5N` unique random pairs",
        "(mean degree 10), `maps='general'`, `init='random'`, float32, `x: [N, d]`.",
        "",
        "| N | d | " + " | ".join(report["methods"]) + " | matrix-free speed-up vs assembled (sparse.mm / gather) |",
        "|---|---|" + "---|" * (len(report["methods"]) + 1),
    ]
    for case in report["cases"]:
        res = case["results"]
        ratio = " / ".join(_speedup(res, m) for m in ("assembled_spmm", "assembled_gather"))
        cells = " | ".join(_cell(res.get(m)) for m in report["methods"])
        lines.append(f"| {case['num_nodes']} | {case['dim']} | {cells} | {ratio} |")
    target = report["target"]
    lines += [
        "",
        f"Target (matrix-free >= 3x faster than assembled spmm at N=10k, d=16): vs sparse.mm "
        f"{target['speedup_vs_sparse_mm']}, vs assembled + gather spmm {target['speedup']} -> "
        f"{'met' if target['met'] else 'NOT met'}.",
        "",
        "Methods: `matrix_free` = `CellularSheaf.laplacian`; `assembled_spmm` = `laplacian_matrix()`",
        "(COO assembly + coalesce) each step + `torch.sparse.mm` (its backward forms the dense `[Nd, Nd]`",
        "product `grad_y x^T` before masking it, hence its memory); `assembled_gather` = the same assembly +",
        "a gather/`index_add` spmm on the matrix's indices and values (backward stays sparse); `nsd_spmm` = Neural Sheaf Diffusion's",
        "scheme (block indices built once, vectorised; per-step block values + uncoalesced gather/`index_add`",
        "spmm, as `torch_sparse.spmm`); `dense` = dense `[Nd, Nd]` L each step (N <= 1000);",
        "`skipped (memory)` = the",
        "estimated working set is over the budget; `skipped (time)` = an assembled case estimated over",
        f"{STEP_TIME_LIMIT_S:.0f} s per step; `-` = not run (dense above N = {DENSE_MAX_NODES}).",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    parser.add_argument("--dims", type=int, nargs="+", default=list(DIMS))
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per case (the project's rule: 1)")
    parser.add_argument("--memory-budget-gb", type=float, default=12.0)
    parser.add_argument("--repeat-scale", type=float, default=1.0, help="multiplies the repeats per size")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=ROOT / "benchmarks/results/sheaf_ops.json")
    parser.add_argument("--markdown", type=Path, default=ROOT / "benchmarks/results/sheaf_ops.md")
    args = parser.parse_args()

    with open("/proc/meminfo") as f:
        available = int(next(line for line in f if line.startswith("MemAvailable")).split()[1]) * 1024
    budget = min(args.memory_budget_gb * GIB, 0.8 * available)
    grid = [(n, d) for n in args.sizes for d in args.dims]
    cases, started = [], time.perf_counter()
    bar = tqdm(total=len(grid) * len(args.methods), desc="sheaf_ops")
    for n, d in grid:
        results = {}
        for method in args.methods:
            bar.set_postfix_str(f"N={n} d={d} {method}")
            estimate = estimate_bytes(method, n, d)
            nnz = (n + MEAN_DEGREE * n) * d * d
            if method == "dense" and n > DENSE_MAX_NODES:
                results[method] = None
            elif estimate > budget:
                results[method] = {"status": f"skipped (memory: {estimate / 1e9:.1f} GB est.)", "estimate_gb": estimate / 1e9}
            elif nnz * SECONDS_PER_NNZ.get(method, 0.0) > STEP_TIME_LIMIT_S:
                seconds = nnz * SECONDS_PER_NNZ[method]
                results[method] = {"status": f"skipped (time: {seconds:.0f} s per step est.)", "estimate_gb": estimate / 1e9}
            else:
                repeats = max(1, round(REPEATS.get(n, 3) * args.repeat_scale))
                results[method] = run_isolated(method, n, d, repeats, args.threads, args.seed)
                results[method]["estimate_gb"] = estimate / 1e9
            bar.update()
        cases.append({"num_nodes": n, "dim": d, "num_edges": MEAN_DEGREE * n // 2, "results": results})
    bar.close()

    target_case = next((c for c in cases if c["num_nodes"] == 10_000 and c["dim"] == 16), None)
    target = {"case": "N=10000, d=16, matrix_free vs assembled (assembled_gather: the faster assembled path)"}
    if target_case:
        res = target_case["results"]
        target["speedup_vs_sparse_mm"] = _speedup(res, "assembled_spmm")
        if target["speedup_vs_sparse_mm"] == "-" and res.get("assembled_spmm"):
            target["speedup_vs_sparse_mm"] = f"cannot run ({res['assembled_spmm']['status']})"
        target["speedup"] = _speedup(res, "assembled_gather")
        target["met"] = target["speedup"] != "-" and float(target["speedup"][:-1]) >= 3.0
    else:
        target.update(speedup_vs_sparse_mm="not run", speedup="not run", met=False)
    report = {
        "benchmark": "sheaf Laplacian apply, forward + backward, learnable general maps rebuilt each step",
        "command": ".venv/bin/python benchmarks/sheaf_ops.py" + (
            "" if args.sizes == list(SIZES) and args.dims == list(DIMS) and args.methods == list(METHODS)
            and args.threads == 1 and args.repeat_scale == 1.0 else " (non-default arguments: see 'arguments')"
        ),
        "arguments": {k: str(v) for k, v in vars(args).items()},
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": machine(args.threads),
        "memory_budget_gb": budget / 1e9,
        "memory_measure": "peak_rss_mb: ru_maxrss of the forked case process minus its RSS at start (all allocations, torch included)",
        "time_measure": "median wall time of one step: maps from parameters + L x + backward of <Lx, g>, after one warm-up",
        "methods": list(args.methods),
        "target": target,
        "total_s": time.perf_counter() - started,
        "cases": cases,
    }
    atomic_write_text(args.json, json.dumps(report, indent=1) + "\n")
    atomic_write_text(args.markdown, markdown(report))
    print(markdown(report))


if __name__ == "__main__":
    main()
