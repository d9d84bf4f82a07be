"""Per-epoch metrics to JSONL and CSV in the run directory, and to TensorBoard (run_dir/tb) as each epoch ends."""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path


class TensorBoardMissing(RuntimeError):
    """--tensorboard was asked for and the tensorboard package cannot be imported."""


class MetricsWriter:
    def __init__(self, run_dir: Path, tensorboard: bool = True) -> None:
        self.jsonl_path = run_dir / "metrics.jsonl"
        self.csv_path = run_dir / "metrics.csv"
        self.tb_dir: Path | None = None
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as exc:  # a dependency of the project: a broken install, said so, not skipped
                raise TensorBoardMissing(
                    f"--tensorboard: the tensorboard package does not import ({exc}); install "
                    f"the project's dependencies (pip install -e .), or pass --no-tensorboard"
                ) from None
            self.tb_dir = run_dir / "tb"
            self._tb = SummaryWriter(str(self.tb_dir))

    def write(self, row: dict) -> None:
        with open(self.jsonl_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        self._rewrite_csv()
        if self._tb is not None:
            step = int(row.get("episodes", row.get("epoch", 0)))
            for key, value in row.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                    self._tb.add_scalar(key, value, step)
            self._tb.flush()

    def _rewrite_csv(self) -> None:
        # Rewritten whole from the JSONL so that columns added later (or a resumed run)
        # never misalign a row.
        rows = read_metrics(self.jsonl_path)
        columns: list[str] = []
        for row in rows:
            columns += [k for k in row if k not in columns]
        with open(self.csv_path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=columns)
            writer.writeheader()
            writer.writerows(rows)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def read_metrics(path: Path) -> list[dict]:
    """Every complete row. A last line without its newline is one being written now (or torn by a crash)
    and is not a row yet."""
    if not path.is_file():
        return []
    text = path.read_text()
    return [json.loads(line) for line in text[: text.rfind("\n") + 1].splitlines() if line.strip()]


def set_aside_rows_from(path: Path, epoch: int) -> Path | None:
    """Makes `path` hold only the epochs before `epoch`, the one a run (re)starts at: 0 with no checkpoint,
    the checkpoint's epoch otherwise. Rows from `epoch` on were written by a run whose checkpoint is gone
    or older than them; the run writes those epochs again, and appending would leave two of each in one
    curve. The file as it was is kept whole beside it (metrics.superseded-<n>.jsonl), so nothing is lost;
    returns that path, or None when there was nothing to set aside."""
    if not path.is_file():
        return None
    text = path.read_text()
    rows = read_metrics(path)
    torn = bool(text) and not text.endswith("\n")  # a crash mid-write; the next row would join that line
    if not torn and all(r["epoch"] < epoch for r in rows):
        return None
    n = 1
    while (aside := path.with_name(f"{path.stem}.superseded-{n}{path.suffix}")).exists():
        n += 1
    kept = "".join(json.dumps(r) + "\n" for r in rows if r["epoch"] < epoch)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(kept)
    os.replace(path, aside)
    os.replace(tmp, path)
    return aside
