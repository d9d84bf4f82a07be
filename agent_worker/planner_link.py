"""The worker's Zenoh edge: one session, one PlannerClient, used as SubgoalSource and
EpisodeSink by the loop. Everything the loop sees is numpy in, numpy (or None) out."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import zenoh

from agent_worker.config import WorkerConfig
from hp_common.goal_bounds import GoalBounds
from protocol.client import Plan, PlannerClient
from protocol.zenoh_config import ZenohSettings, make_zenoh_config

log = logging.getLogger("hp.worker.planner")


class PlannerLink:
    """Binds the worker's k and deadline to the client's calls, and has the client refuse subgoals outside the
    goals this worker has seen (hp_common.goal_bounds: a box learned from its first episodes' achieved and
    desired goals, grown 10-fold; +-1e6 until then). A refused reply counts as `error.bad_reply` and the
    episode acts on its final goal alone, as with no planner."""

    def __init__(self, client: PlannerClient, k: int | None, timeout_s: float) -> None:
        self.client = client
        self.k = k
        self.timeout_s = timeout_s
        self.bounds: GoalBounds | None = None  # made at the first call, from its goal size
        client.plausible = self._plausible

    def _plausible(self, subgoals: np.ndarray) -> bool:
        return self.bounds is None or self.bounds.admits(subgoals)

    def _bounds_for(self, goal_dim: int) -> GoalBounds:
        if self.bounds is None or self.bounds.lo.shape != (goal_dim,):
            self.bounds = GoalBounds(goal_dim)
        return self.bounds

    def plan_many(self, starts: np.ndarray, goals: np.ndarray) -> Sequence[Plan | None]:
        self._bounds_for(np.shape(goals)[-1])
        return self.client.plan_many(starts, goals, k=self.k, timeout_s=self.timeout_s)

    def publish_episode(self, achieved_goals: np.ndarray, desired_goal: np.ndarray, success: bool, **extra) -> int:
        goals = np.vstack([np.asarray(achieved_goals, np.float32), np.asarray(desired_goal, np.float32)[None]])
        self._bounds_for(goals.shape[1]).observe(goals)
        return self.client.publish_episode(achieved_goals, desired_goal, success, **extra)

    @property
    def counters(self) -> dict[str, int]:
        return dict(self.client.counters)


@contextlib.contextmanager
def open_planner_link(config: WorkerConfig, worker_id: str, outbox_dir: Path | None = None) -> Iterator[PlannerLink]:
    """`outbox_dir`: where the published episodes are kept (protocol/outbox.py), so that this worker restarted on
    the same run directory (by hp-run, torchrun, a container's restart) goes on with its stream and the planner
    gets by replay what it published before (e.g. while cut off from the planner). None: in memory."""
    # Peer mode with retries: the worker may start before the planner (its router) and must
    # ride out planner restarts; until connected, queries simply get no reply.
    settings = ZenohSettings(mode="peer", connect=list(config.connect), retry_connect=True, security=config.security)
    with zenoh.open(make_zenoh_config(settings)) as session:
        client = PlannerClient(
            session,
            config.env,
            prefix=config.prefix,
            worker_id=worker_id,
            timeout_s=config.plan_timeout_s,
            outbox_dir=outbox_dir,
        )
        try:
            yield PlannerLink(client, config.subgoals, config.plan_timeout_s)
        finally:
            client.close()
