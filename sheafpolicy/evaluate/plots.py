"""Figures (matplotlib, Agg, PNG): training curves per method and success per method / fault severity."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from sheafpolicy.train.metrics import read_metrics  # noqa: E402

__all__ = ["plot_demo", "plot_success_vs_severity"]


def _smooth(values: list[float], width: int) -> list[float]:
    """Trailing moving average over ``width`` points."""
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v - (values[i - width] if i >= width else 0.0)
        out.append(total / min(i + 1, width))
    return out


def plot_demo(metrics_csv: dict[str, Path], success: dict[str, tuple[float, int]], path: str | Path) -> Path:
    """Left: training loss against step per method; right: success rate per method.

    metrics_csv: ``{method: run_dir/metrics.csv}``; success: ``{method: (rate in [0, 1], episodes)}``.
    """
    fig, (ax_loss, ax_success) = plt.subplots(1, 2, figsize=(10, 4))
    for name, csv_path in metrics_csv.items():
        rows = read_metrics(csv_path)
        steps = [r["step"] for r in rows]
        key = "diffusion" if rows and "diffusion" in rows[0] else "loss"
        values = [r[key] for r in rows]
        ax_loss.plot(steps, _smooth(values, max(1, len(values) // 20)), label=name)
    ax_loss.set(xlabel="training step", ylabel="diffusion loss (smoothed)", yscale="log", title="training")
    ax_loss.legend()
    names = list(success)
    rates = [100 * success[n][0] for n in names]
    bars = ax_success.bar(names, rates, color=["C0", "C1", "C2", "C3", "C4"][: len(names)])
    for bar, name in zip(bars, names):
        ax_success.annotate(f"{rates[names.index(name)]:.0f}% of {success[name][1]}", (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                            ha="center", va="bottom")
    ax_success.set(ylabel="success rate (%)", ylim=(0, 105), title="evaluation")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_success_vs_severity(
    curves: dict[str, list[tuple[float, float]]], xlabel: str, path: str | Path, title: str = ""
) -> Path:
    """``curves {method: [(severity, success rate), ...]}`` as lines, one per method."""
    fig, ax = plt.subplots(figsize=(5, 4))
    for name, points in curves.items():
        xs, ys = zip(*sorted(points))
        ax.plot(xs, [100 * y for y in ys], marker="o", label=name)
    ax.set(xlabel=xlabel, ylabel="success rate (%)", ylim=(0, 105), title=title)
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
