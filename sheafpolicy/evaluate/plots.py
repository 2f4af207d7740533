"""Figures (matplotlib, Agg, PNG): training curves per method and success per method / fault severity."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from sheafpolicy.evaluate.report import mean_std  # noqa: E402
from sheafpolicy.train.metrics import read_metrics  # noqa: E402

__all__ = ["plot_demo", "plot_frame_strip", "plot_success_by_method", "plot_success_vs_severity", "plot_training_curves"]


def save_figure(fig, path: str | Path) -> Path:
    """Lay out ``fig``, write it to ``path`` (PNG, parents created) and close it."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _smooth(values: list[float], width: int) -> list[float]:
    """Trailing moving average over ``width`` points."""
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v - (values[i - width] if i >= width else 0.0)
        out.append(total / min(i + 1, width))
    return out


def _plot_losses(ax, metrics_csv: dict[str, list[Path]]) -> None:
    """Smoothed diffusion loss against step: one thin line per run, their mean bold, a colour per method."""
    for color, (name, paths) in enumerate(metrics_csv.items()):
        curves = []
        for csv_path in paths:
            rows = read_metrics(csv_path)
            key = "diffusion" if rows and "diffusion" in rows[0] else "loss"
            values = [r[key] for r in rows]
            curves.append(([r["step"] for r in rows], _smooth(values, max(1, len(values) // 20))))
            if len(paths) > 1:
                ax.plot(*curves[-1], color=f"C{color}", alpha=0.3, linewidth=0.8)
        length = min(len(steps) for steps, _ in curves)
        mean = [sum(values[i] for _, values in curves) / len(curves) for i in range(length)]
        label = name if len(paths) == 1 else f"{name} (mean of {len(paths)} seeds)"
        ax.plot(curves[0][0][:length], mean, color=f"C{color}", label=label)
    ax.set(xlabel="training step", ylabel="diffusion loss (smoothed)", yscale="log", title="training")
    ax.legend()


def plot_training_curves(metrics_csv: dict[str, list[Path]], path: str | Path, title: str = "") -> Path:
    """Diffusion loss against training step; ``metrics_csv {method: [run_dir/metrics.csv per seed]}``."""
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    _plot_losses(ax, metrics_csv)
    if title:
        ax.set_title(title)
    return save_figure(fig, path)


def plot_success_by_method(success: dict[str, dict[str, list[float]]], path: str | Path, title: str = "") -> Path:
    """Grouped bars of mean success (one group per method, one bar per condition), seeds as dots.

    success: ``{condition: {method: [success rate per seed]}}``; error bars are the std over seeds.
    """
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    conditions = list(success)
    methods = list(dict.fromkeys(m for per in success.values() for m in per))
    width = 0.8 / len(conditions)
    for k, condition in enumerate(conditions):
        xs, means, stds = [], [], []
        for i, method in enumerate(methods):
            rates = [100 * r for r in success[condition].get(method, [])]
            if not rates:
                continue
            mean, std = mean_std(rates)
            xs.append(i + (k - (len(conditions) - 1) / 2) * width)
            means.append(mean)
            stds.append(std)
            ax.scatter([xs[-1]] * len(rates), rates, color="k", s=8, zorder=3)
        ax.bar(xs, means, width, yerr=stds, capsize=3, label=condition)
    ax.set_xticks(range(len(methods)), methods)
    ax.set(ylabel="success rate (%, mean +- std over seeds)", ylim=(0, 105), title=title)
    ax.legend()
    return save_figure(fig, path)


def plot_demo(metrics_csv: dict[str, Path], summaries: dict[str, dict], path: str | Path) -> Path:
    """Left: diffusion loss against training step per method; right: success rate and goal coverage.

    metrics_csv: ``{method: run_dir/metrics.csv}``; summaries: ``{method: report.summarize(rows)}``.
    """
    fig, (ax_loss, ax_eval) = plt.subplots(1, 2, figsize=(11, 4))
    _plot_losses(ax_loss, {name: [csv_path] for name, csv_path in metrics_csv.items()})
    names = list(summaries)
    width = 0.8 / len(names)
    for k, name in enumerate(names):
        s = summaries[name]
        means = [100 * s.get(f"{m}_mean", 0.0) for m in ("success", "coverage")]
        stds = [0.0, 100 * s.get("coverage_std", 0.0)]
        xs = [i + (k - (len(names) - 1) / 2) * width for i in range(2)]
        bars = ax_eval.bar(xs, means, width, yerr=stds, capsize=3, label=f"{name} ({s['episodes']} episodes)")
        for bar, mean in zip(bars, means):
            ax_eval.annotate(f"{mean:.0f}%", (bar.get_x() + bar.get_width() / 2, bar.get_height()), ha="center", va="bottom")
    ax_eval.set_xticks([0, 1], ["success rate", "goal coverage (mean +- std)"])
    ax_eval.set(ylabel="%", ylim=(0, 105), title="evaluation")
    ax_eval.legend()
    return save_figure(fig, path)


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
    return save_figure(fig, path)


def plot_frame_strip(video: str | Path, path: str | Path, frames: int = 6) -> Path:
    """``frames`` evenly spaced frames of a rollout video side by side, each titled by its control step."""
    import imageio.v2 as imageio

    images = imageio.mimread(video, memtest=False)
    picks = sorted({round(i * (len(images) - 1) / max(1, frames - 1)) for i in range(frames)})
    fig, axes = plt.subplots(1, len(picks), figsize=(2.4 * len(picks), 2.2), squeeze=False)
    for ax, k in zip(axes[0], picks):
        ax.imshow(images[k])
        ax.set_title(f"step {k}", fontsize=9)
        ax.axis("off")
    return save_figure(fig, path)
