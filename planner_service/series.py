"""The planner's own series for TensorBoard, written while it runs: one run per task, <dir>/<task>.

What the status query and the status lines say, as curves: the loss, the episodes received and qualified, the
buffer fill, train steps and train steps per second, the updates per qualified episode made and those the backlog
cap dropped, how far the served weights lag the trainer (steps and seconds), whether it plans, and the subgoal
queries answered, by outcome (ok, not_ready, error:<code>). The x-axis (step) is the task's episodes received,
which a restored checkpoint carries on, as the workers' curves run over their episodes."""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

from planner_service.tasks import TaskBook

log = logging.getLogger("hp.planner")


def task_scalars(stats: dict[str, Any]) -> dict[str, float]:
    """The series of one task from its stats (TaskState.stats()), finite numbers only."""
    training = stats.get("training") or {}
    out: dict[str, Any] = {
        "planner/loss": stats.get("last_loss"),
        "planner/episodes_received": stats["episodes_received"],
        "planner/qualified_episodes": stats["qualified"],
        "planner/buffer_fill": stats["buffer_fill"],
        "planner/train_steps": stats["train_steps"],
        "planner/model_version": stats["model_version"],
        "planner/ready": float(stats["ready"]),
        "planner/rejected": stats["rejected_total"],
        "planner/updates_per_episode_made": training.get("updates_per_episode_made"),
        "planner/updates_dropped": training.get("updates_dropped"),
        "planner/updates_pending": training.get("updates_pending"),
        "planner/lag_steps": training.get("weights_behind_steps"),
        "planner/lag_s": training.get("weights_age_s"),
    }
    for outcome, n in stats.get("queries", {}).items():
        out[f"queries/{outcome.replace(':', '_')}"] = n
    return {k: float(v) for k, v in out.items() if isinstance(v, (int, float)) and math.isfinite(v)}


class PlannerSeries:
    """SummaryWriters per task under `log_dir`; `write(book)` adds one point of every series."""

    def __init__(self, log_dir: Path) -> None:
        # tensorboard is a dependency: an ImportError here is a broken install, and says so
        from torch.utils.tensorboard import SummaryWriter

        self._writer_class = SummaryWriter
        self.log_dir = Path(log_dir)
        self._writers: dict[str, Any] = {}
        self._last: dict[str, tuple[float, int]] = {}  # task -> (monotonic time, train steps) at its last point
        self.points = 0

    def write(self, book: TaskBook) -> None:
        for task, ts in list(book.tasks.items()):
            if ts.planner is None:
                continue
            stats = ts.stats()
            scalars = task_scalars(stats)
            now, steps = time.monotonic(), int(stats["train_steps"])
            last = self._last.get(task)
            if last is not None and now > last[0]:
                scalars["planner/train_steps_per_s"] = (steps - last[1]) / (now - last[0])
            self._last[task] = (now, steps)
            writer = self._writers.get(task)
            if writer is None:
                writer = self._writers[task] = self._writer_class(str(self.log_dir / task))
            step = int(stats["episodes_received"])
            for key, value in scalars.items():
                writer.add_scalar(key, value, step)
            writer.flush()
            self.points += 1

    def close(self) -> None:
        for writer in self._writers.values():
            writer.close()
        self._writers.clear()
