"""Training metrics: one CSV row per logged step (and TensorBoard scalars when it is installed)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from sheafpolicy.train.checkpoint import atomic_write_text

__all__ = ["MetricsLogger", "read_metrics"]


def read_metrics(path: str | Path) -> list[dict[str, float]]:
    """The rows of a metrics CSV as floats (``step`` included)."""
    path = Path(path)
    if not path.is_file():
        return []
    with path.open(newline="") as handle:
        return [{k: float(v) for k, v in row.items() if v not in ("", None)} for row in csv.DictReader(handle)]


class MetricsLogger:
    """Appends ``{"step": s, name: value, ...}`` rows to ``metrics.csv``.

    ``resume_step``: rows after that step (written by the interrupted run after its last
    checkpoint) are dropped, so a resumed run's CSV equals an uninterrupted run's.
    The column set is fixed by the first row; a later row with a new key is an error.
    """

    def __init__(self, path: str | Path, resume_step: int | None = None, tensorboard: bool = True):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.columns: list[str] | None = None
        if resume_step is None:
            self.path.unlink(missing_ok=True)
        elif self.path.is_file():
            with self.path.open(newline="") as handle:
                reader = csv.DictReader(handle)
                self.columns = list(reader.fieldnames or []) or None
                kept = [row for row in reader if float(row["step"]) <= resume_step]
            buffer = io.StringIO()
            if self.columns:
                writer = csv.DictWriter(buffer, fieldnames=self.columns)
                writer.writeheader()
                writer.writerows(kept)
            atomic_write_text(self.path, buffer.getvalue())
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is optional
                SummaryWriter = None
            if SummaryWriter is not None:
                self._tb = SummaryWriter(log_dir=str(self.path.parent / "tensorboard"), purge_step=resume_step)

    def log(self, step: int, values: dict[str, float]) -> None:
        row = {"step": step, **{k: float(v) for k, v in values.items()}}
        if self.columns is None:
            self.columns = list(row)
            with self.path.open("w", newline="") as handle:
                csv.DictWriter(handle, fieldnames=self.columns).writeheader()
        unknown = set(row) - set(self.columns)
        if unknown:
            raise ValueError(f"metrics {sorted(unknown)} are not columns of {self.path} ({self.columns})")
        with self.path.open("a", newline="") as handle:
            csv.DictWriter(handle, fieldnames=self.columns).writerow({k: repr(v) if isinstance(v, float) else v for k, v in row.items()})
        if self._tb is not None:
            for name, value in values.items():
                self._tb.add_scalar(name, float(value), step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
