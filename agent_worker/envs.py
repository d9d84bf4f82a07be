"""Making goal-conditioned envs by id, and checking they really are goal-conditioned."""
from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from typing import Callable

import gymnasium as gym
import numpy as np

_REGISTERED = False


class EnvSpecError(ValueError):
    """The env id is unknown, or the env lacks the goal-conditioned interface."""


def register_envs() -> None:
    """Register gymnasium-robotics' envs and ours, once per process."""
    global _REGISTERED
    if _REGISTERED:
        return
    # gymnasium-robotics prints a notice about its Adroit envs on import (which we do not
    # use) to stderr; keep it out of every worker's log.
    with contextlib.redirect_stderr(io.StringIO()):
        import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    from agent_worker import restricted_push  # noqa: F401  (registers the RestrictedFetchPush*-v4 ids)

    _REGISTERED = True


@dataclass(frozen=True)
class GoalEnvInfo:
    env_id: str
    obs_dim: int
    goal_dim: int
    action_dim: int
    max_u: float
    max_episode_steps: int
    distance_threshold: float
    compute_reward: Callable[[np.ndarray, np.ndarray, object], np.ndarray]


def make_env(env_id: str, seed: int | None = None, **kwargs) -> gym.Env:
    register_envs()
    try:
        env = gym.make(env_id, **kwargs)
    except gym.error.Error as exc:  # NameNotFound, VersionNotFound, ... are all gym.error.Error
        goal_envs = ", ".join(sorted(i for i in gym.registry if i.startswith(("Fetch", "Restricted")) and i.endswith("-v4")))
        raise EnvSpecError(
            f"unknown env id {env_id!r} ({exc}). Expected a goal-conditioned gymnasium-robotics id such as "
            f"FetchReach-v4, FetchPush-v4, FetchSlide-v4, FetchPickAndPlace-v4; the Fetch ones registered here: {goal_envs}; Hand and AntMaze ids work too"
        ) from exc
    check_goal_env(env, env_id)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def check_goal_env(env: gym.Env, env_id: str) -> None:
    space = env.observation_space
    needed = ("observation", "achieved_goal", "desired_goal")
    if not isinstance(space, gym.spaces.Dict) or any(k not in space.spaces for k in needed):
        raise EnvSpecError(
            f"{env_id} is not goal-conditioned: expected a Dict observation space with keys {needed}, "
            f"got {space}"
        )
    if not callable(getattr(env.unwrapped, "compute_reward", None)):
        raise EnvSpecError(f"{env_id} is not goal-conditioned: env.unwrapped.compute_reward(achieved, desired, info) is missing")
    if not isinstance(env.action_space, gym.spaces.Box):
        raise EnvSpecError(f"{env_id}: DDPG needs a continuous (Box) action space, got {env.action_space}")
    if env.spec is None or env.spec.max_episode_steps is None:
        raise EnvSpecError(f"{env_id}: expected a time limit (spec.max_episode_steps)")


def env_info(env: gym.Env) -> GoalEnvInfo:
    space = env.observation_space
    high = env.action_space.high
    if not np.allclose(high, high.flat[0]) or not np.allclose(env.action_space.low, -high):
        raise EnvSpecError(f"{env.spec.id}: expected a symmetric action box [-u, u], got {env.action_space}")
    return GoalEnvInfo(
        env_id=env.spec.id,
        obs_dim=int(space["observation"].shape[0]),
        goal_dim=int(space["desired_goal"].shape[0]),
        action_dim=int(env.action_space.shape[0]),
        max_u=float(high.flat[0]),
        max_episode_steps=int(env.spec.max_episode_steps),
        distance_threshold=float(getattr(env.unwrapped, "distance_threshold", 0.05)),
        compute_reward=env.unwrapped.compute_reward,
    )
