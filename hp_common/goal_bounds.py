"""Which goal values are plausible for a task: a box learned from its first episodes.

An episode can be finite and well-formed and still absurd (achieved goals at 1e30), and one such
episode moves the planner's normaliser, and so every plan, by orders of magnitude; a subgoal reply can be
as absurd, and the worker would chase it for a whole episode. The planner checks episodes, the worker the
subgoals it is sent, each against a box of its own. Each task's
first `LEARN_EPISODES` accepted episodes set a box per goal dimension; later episodes with any
value outside the box grown by `MARGIN` times its size (at least 1 unit) are rejected. Values
beyond `ABS_LIMIT` are never accepted, also while the box is being learned. Pure numpy."""

from __future__ import annotations

import numpy as np

LEARN_EPISODES = 20
MARGIN = 10.0
ABS_LIMIT = 1e6


class GoalBounds:
    def __init__(self, goal_dim: int) -> None:
        self.lo = np.full(goal_dim, np.inf)
        self.hi = np.full(goal_dim, -np.inf)
        self.seen = 0

    @property
    def learned(self) -> bool:
        return self.seen >= LEARN_EPISODES

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """The accepted range per dimension (+-ABS_LIMIT until learned)."""
        if not self.learned:
            return np.full_like(self.lo, -ABS_LIMIT), np.full_like(self.hi, ABS_LIMIT)
        pad = MARGIN * np.maximum(self.hi - self.lo, 1.0)
        return np.maximum(self.lo - pad, -ABS_LIMIT), np.minimum(self.hi + pad, ABS_LIMIT)

    def admits(self, achieved_goals: np.ndarray) -> bool:
        lo, hi = self.box()
        return bool(np.all(achieved_goals >= lo) and np.all(achieved_goals <= hi))

    def observe(self, achieved_goals: np.ndarray) -> None:
        """An accepted episode: widens the box while it is being learned."""
        if not self.learned:
            self.lo = np.minimum(self.lo, achieved_goals.min(axis=0))
            self.hi = np.maximum(self.hi, achieved_goals.max(axis=0))
            self.seen += 1

    def state(self) -> dict:
        return {"lo": self.lo.tolist(), "hi": self.hi.tolist(), "seen": self.seen}

    def load(self, st: dict) -> None:
        self.lo, self.hi, self.seen = np.asarray(st["lo"], float), np.asarray(st["hi"], float), int(st["seen"])
