"""Collect episodes from a set of envs with the current policy and goal schedule.

The planner enters only through `SubgoalSource`: something that, for a batch of
(start achieved goal, final goal) pairs, returns a plan or None per pair. None (no planner,
not ready, too slow) means the episode acts on g alone, on exactly the same code path.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import gymnasium as gym
import numpy as np

from agent_worker.config import StoredGoal
from agent_worker.ddpg import DDPGAgent
from agent_worker.envs import episode_success
from agent_worker.her_buffer import Episode
from agent_worker.subgoals import advance_subgoal, goal_sequence
from hp_common.goal_geometry import GoalGeometry

log = logging.getLogger("hp.worker")


class PlanLike(Protocol):
    subgoals: np.ndarray
    model_version: int


class SubgoalSource(Protocol):
    def plan_many(self, starts: np.ndarray, goals: np.ndarray) -> Sequence[PlanLike | None]: ...


@dataclass
class RolloutBatch:
    episodes: list[Episode]
    final_goals: np.ndarray  # (n, goal_dim) the desired goal g of each episode
    successes: np.ndarray  # (n,) the env's success verdict at the last step (envs.episode_success)
    had_plan: np.ndarray  # (n,) bool
    subgoals_reached: np.ndarray  # (n,) int: how many planned subgoals were passed
    plan_versions: list[int] = field(default_factory=list)  # model versions of the plans used

    @property
    def env_steps(self) -> int:
        return sum(len(e) for e in self.episodes)


def fits(subgoals: np.ndarray, goal_dim: int) -> bool:
    """Whether a plan's subgoals are (k >= 1, goal_dim) finite numbers. The planner link checks every reply
    (and counts the bad ones, `error.bad_reply`); this is the rollout's own guard for any SubgoalSource: a plan
    that does not fit is no plan, never an exception in the middle of a training epoch."""
    sg = np.asarray(subgoals)
    if sg.ndim == 2 and sg.shape[0] >= 1 and sg.shape[1] == goal_dim and np.isfinite(sg).all():
        return True
    log.warning("a plan with subgoals of shape %s for goals of size %d is left out", list(sg.shape), goal_dim)
    return False


def run_episodes(
    envs: Sequence[gym.Env],
    agent: DDPGAgent,
    rng: np.random.Generator,
    *,
    noise_eps: float = 0.0,
    random_eps: float = 0.0,
    planner: SubgoalSource | None = None,
    subgoal_geometry: GoalGeometry,
    subgoal_factor: float = 2.0,
    stored_goal: StoredGoal = StoredGoal.FINAL,
) -> RolloutBatch:
    """One episode in each env, stepped in lock-step so the actor runs batched."""
    n = len(envs)
    resets = [env.reset() for env in envs]
    obs = np.stack([o["observation"] for o, _ in resets]).astype(np.float32)
    ag = np.stack([o["achieved_goal"] for o, _ in resets]).astype(np.float32)
    final_goals = np.stack([o["desired_goal"] for o, _ in resets]).astype(np.float32)

    plans = planner.plan_many(ag.copy(), final_goals.copy()) if planner is not None else [None] * n
    plans = [p if p is None or fits(p.subgoals, final_goals.shape[1]) else None for p in plans]
    schedules = [goal_sequence(p.subgoals if p is not None else None, g) for p, g in zip(plans, final_goals)]
    index = np.zeros(n, np.int64)

    # Copies: obs and ag are overwritten in place at every step.
    obs_hist, ag_hist = [[o.copy()] for o in obs], [[a.copy()] for a in ag]
    goal_hist: list[list[np.ndarray]] = [[] for _ in range(n)]
    act_hist: list[list[np.ndarray]] = [[] for _ in range(n)]
    active = np.ones(n, bool)
    successes = np.zeros(n, np.float32)
    terminal = np.zeros(n, bool)

    while active.any():
        for i in np.flatnonzero(active):  # Algorithm 1, step 7: switch before acting
            index[i] = advance_subgoal(int(index[i]), ag[i], schedules[i], subgoal_geometry, subgoal_factor)
        pursued = np.stack([schedules[i][index[i]] for i in range(n)])
        actions = agent.act(obs, pursued, rng, noise_eps, random_eps)
        for i in np.flatnonzero(active):
            o, _, terminated, truncated, info = envs[i].step(actions[i])
            obs[i], ag[i] = o["observation"], o["achieved_goal"]
            obs_hist[i].append(obs[i].copy())
            ag_hist[i].append(ag[i].copy())
            act_hist[i].append(actions[i])
            goal_hist[i].append(final_goals[i] if stored_goal is StoredGoal.FINAL else pursued[i])
            if terminated or truncated:
                active[i] = False
                successes[i] = episode_success(info)
                terminal[i] = terminated

    episodes = [
        Episode(
            obs=np.asarray(obs_hist[i], np.float32),
            achieved_goals=np.asarray(ag_hist[i], np.float32),
            desired_goals=np.asarray(goal_hist[i], np.float32),
            actions=np.asarray(act_hist[i], np.float32),
            terminal=bool(terminal[i]),
        )
        for i in range(n)
    ]
    had_plan = np.array([p is not None for p in plans])
    # index counts the goals left behind; the final goal is never left, so index <= k.
    reached = np.where(had_plan, index, 0)
    versions = [int(p.model_version) for p in plans if p is not None]
    return RolloutBatch(episodes, final_goals, successes, had_plan, reached, versions)
