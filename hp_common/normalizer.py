"""Running mean/std normaliser, as in the DDPG+HER reference (eps 0.01, clip +-5).

The one normaliser of the project: the workers' observations and goals, and the planner's
goals (start, destination and subgoals share one). Statistics are float64 sums so that
millions of updates do not drift; normalised values are float32. Pure numpy; the torch side
only ever sees the (mean, std) it is handed at update time.
"""

from __future__ import annotations

import numpy as np


class RunningNormalizer:
    def __init__(self, size: int, eps: float = 1e-2, clip_range: float = 5.0) -> None:
        self.size = size
        self.eps = eps
        self.clip_range = clip_range
        self.sum = np.zeros(size, np.float64)
        self.sumsq = np.zeros(size, np.float64)
        self.count = 0
        self.mean = np.zeros(size, np.float32)
        self.std = np.ones(size, np.float32)

    def update(self, x: np.ndarray) -> None:
        self.add_stats(self.batch_stats(x))

    def batch_stats(self, x: np.ndarray) -> np.ndarray:
        """[sum (size), sum of squares (size), count (1)] of a batch, float64: what a training
        group sums over its members before every member adds the total (`add_stats`)."""
        x = np.asarray(x, np.float64).reshape(-1, self.size)
        return np.concatenate([x.sum(axis=0), np.square(x).sum(axis=0), [x.shape[0]]])

    def add_stats(self, stats: np.ndarray) -> None:
        n = self.size
        self.sum += stats[:n]
        self.sumsq += stats[n : 2 * n]
        self.count += int(stats[2 * n])
        self._recompute()

    def _recompute(self) -> None:
        if self.count == 0:
            return
        mean = self.sum / self.count
        # eps**2 floor, as the reference: a constant input dimension gets std = eps, not 0.
        var = np.maximum(self.eps**2, self.sumsq / self.count - np.square(mean))
        self.mean = mean.astype(np.float32)
        self.std = np.sqrt(var).astype(np.float32)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return np.clip((x - self.mean) / self.std, -self.clip_range, self.clip_range).astype(np.float32)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"sum": self.sum.copy(), "sumsq": self.sumsq.copy(), "count": np.array(self.count, np.int64)}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.sum = np.asarray(state["sum"], np.float64).copy()
        self.sumsq = np.asarray(state["sumsq"], np.float64).copy()
        self.count = int(state["count"])
        self._recompute()
