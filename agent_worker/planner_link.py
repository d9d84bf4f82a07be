"""The worker's Zenoh edge: one session, one PlannerClient, used as SubgoalSource and
EpisodeSink by the loop. Everything the loop sees is numpy in, numpy (or None) out."""
from __future__ import annotations

import contextlib
import logging
from typing import Iterator, Sequence

import numpy as np
import zenoh

from agent_worker.config import WorkerConfig
from protocol.client import Plan, PlannerClient
from protocol.zenoh_config import ZenohSettings, make_zenoh_config

log = logging.getLogger("hp.worker.planner")


class PlannerLink:
    """Binds the worker's k and deadline to the client's calls."""

    def __init__(self, client: PlannerClient, k: int | None, timeout_s: float) -> None:
        self.client = client
        self.k = k
        self.timeout_s = timeout_s

    def plan_many(self, starts: np.ndarray, goals: np.ndarray) -> Sequence[Plan | None]:
        return self.client.plan_many(starts, goals, k=self.k, timeout_s=self.timeout_s)

    def publish_episode(self, achieved_goals: np.ndarray, desired_goal: np.ndarray, success: bool, **extra) -> int:
        return self.client.publish_episode(achieved_goals, desired_goal, success, **extra)

    @property
    def counters(self) -> dict[str, int]:
        return dict(self.client.counters)


@contextlib.contextmanager
def open_planner_link(config: WorkerConfig, worker_id: str) -> Iterator[PlannerLink]:
    # Peer mode with retries: the worker may start before the planner (its router) and must
    # ride out planner restarts; until connected, queries simply get no reply.
    settings = ZenohSettings(mode="peer", connect=list(config.connect), retry_connect=True, security=config.security)
    with zenoh.open(make_zenoh_config(settings)) as session:
        client = PlannerClient(session, config.env, prefix=config.prefix, worker_id=worker_id, timeout_s=config.plan_timeout_s)
        try:
            yield PlannerLink(client, config.subgoals, config.plan_timeout_s)
        finally:
            client.close()
