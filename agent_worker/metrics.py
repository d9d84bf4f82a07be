"""Per-epoch metrics to JSONL and CSV in the run directory, and to TensorBoard if present."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path


class MetricsWriter:
    def __init__(self, run_dir: Path, tensorboard: bool = True) -> None:
        self.jsonl_path = run_dir / "metrics.jsonl"
        self.csv_path = run_dir / "metrics.csv"
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(run_dir / "tb"))
            except ImportError:  # tensorboard is optional
                self._tb = None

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
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
