"""Making goal-conditioned envs by id, and checking they really are goal-conditioned."""

from __future__ import annotations

import contextlib
import io
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from agent_worker.mazes import MAZES, AntPositionInObservation, EndOnFlip, register_mazes, set_ant_gear
from hp_common.goal_geometry import GoalGeometry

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

    register_mazes()

    _REGISTERED = True


@dataclass(frozen=True)
class GoalEnvInfo:
    env_id: str
    obs_dim: int
    goal_dim: int
    action_dim: int
    max_u: float
    max_episode_steps: int
    distance_threshold: float  # success radius of the goal: the env's own, or found from its reward
    compute_reward: Callable[[np.ndarray, np.ndarray, object], np.ndarray]
    reward_success: float = 0.0  # reward of a step that reaches the goal (Fetch, Hand: 0; mazes: 1)
    reward_failure: float = -1.0  # reward of one that does not (Fetch, Hand: -1; mazes: 0)
    rotation_threshold: float | None = None  # the Hand's orientation success angle (0.1 rad); None: no quaternion
    ignore_position: bool = False  # the Hand tasks that judge orientation only (RotateZ, Parallel, XYZ)

    @property
    def geometry(self) -> GoalGeometry:
        return GoalGeometry.for_goal_size(
            self.goal_dim, self.distance_threshold, self.rotation_threshold, self.ignore_position
        )

    @property
    def reward_range(self) -> tuple[float, float]:
        return min(self.reward_success, self.reward_failure), max(self.reward_success, self.reward_failure)

    @property
    def default_gamma(self) -> float:
        """1 - 1/T, the reference's rule: 0.98 for Fetch (T = 50), 0.99 for Hand, 0.99857 for AntMaze U."""
        return 1.0 - 1.0 / self.max_episode_steps


def is_hand_task(env_id: str) -> bool:
    """The Shadow Hand tasks, whose paper defaults differ (k = 2 subgoals, EBP energy clip 2.5)."""
    return env_id.startswith("HandManipulate")


def is_maze_task(env_id: str) -> bool:
    """The ant and point mazes (ours and gymnasium-robotics' own ids): long episodes with 0/1 rewards."""
    return "Maze" in env_id


def make_env(
    env_id: str, seed: int | None = None, end_on_flip: bool = False, ant_gear: float | None = None, **kwargs
) -> gym.Env:
    """A goal env by id (gymnasium-robotics' or ours), checked. Ant mazes only, for any other env an error:
    ``end_on_flip``, the episode ends as a terminal state once the ant lies on its back (mazes.EndOnFlip);
    ``ant_gear``, the torque of the ant's motors per unit of action (mazes.set_ant_gear; None keeps the 150)."""
    register_envs()
    ants = ", ".join(m for m in MAZES if m.startswith("Ant"))
    if end_on_flip and not env_id.startswith("AntMaze"):
        raise EnvSpecError(f"{env_id}: --end-on-flip is for the ant mazes ({ants})")
    if ant_gear is not None and not (env_id.startswith("AntMaze") and np.isfinite(ant_gear) and ant_gear > 0):
        raise EnvSpecError(
            f"{env_id}: --ant-gear {ant_gear} must be a positive torque and is for the ant mazes ({ants})"
        )
    if env_id.startswith("HandManipulatePen"):
        # Its batched reward overwrites a row instead of a column (a batch of 1-2 raises, a larger one gives
        # wrong rewards), and HER recomputes every reward in batches.
        raise EnvSpecError(
            f"{env_id}: gymnasium-robotics 1.4.2's batched compute_reward for the Pen tasks is wrong "
            f"(HandManipulatePen*/_goal_distance indexes a batch as one goal), and HER needs it; the "
            f"Pen tasks are left out. The Block and Egg tasks work"
        )
    try:
        env = gym.make(env_id, **kwargs)
    except gym.error.Error as exc:  # NameNotFound, VersionNotFound, ... are all gym.error.Error
        goal_envs = ", ".join(
            sorted(i for i in gym.registry if i.startswith(("Fetch", "Restricted")) and i.endswith("-v4"))
        )
        raise EnvSpecError(
            f"unknown env id {env_id!r} ({exc}). Expected a goal-conditioned gymnasium-robotics id such as "
            f"FetchReach-v4, FetchPush-v4, FetchSlide-v4, FetchPickAndPlace-v4; the Fetch ones registered here: {goal_envs}; "
            f"our mazes: {', '.join(MAZES)}; Hand ids work too"
        ) from exc
    check_goal_env(env, env_id)
    remove_maze_model_file(env)
    if env_id.startswith("AntMaze"):
        env = AntPositionInObservation(env)
    if ant_gear is not None:
        set_ant_gear(env, ant_gear)
    if end_on_flip:
        env = EndOnFlip(env)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def remove_maze_model_file(env: gym.Env) -> None:
    """gymnasium-robotics' mazes write their MuJoCo model to <tmp>/ant_maze<time>.xml at every make and never
    remove it: every worker, test env and eval left one behind (455 in /tmp after a day here). MuJoCo has
    loaded the model by now and nothing reads the file again, so it goes."""
    path = getattr(env.unwrapped, "tmp_xml_file_path", None)
    if not path:
        return
    path = Path(path)
    if path.parent == Path(tempfile.gettempdir()) and path.name.startswith("ant_maze") and path.suffix == ".xml":
        path.unlink(missing_ok=True)


def _env_parts(env: gym.Env) -> list[gym.Env]:
    """The env and the envs it holds (a maze drives its point or ant env, which has its own generator)."""
    outer = env.unwrapped
    return [outer, *(v for v in vars(outer).values() if isinstance(v, gym.Env))]


def env_state(env: gym.Env) -> dict:
    """What an env carries from one episode into the next, as JSON: the random generators of the env and of
    the envs inside it, which draw the next start and goal. Taken between episodes, it makes a resumed run the
    run that was never stopped. The physics needs nothing: Fetch's and the mazes' resets clear MuJoCo's data,
    and the Hand's keeps only the solver's warm start, which does not change a bit of its next episodes
    (FetchPush, both mazes and BlockRotateZ replay bit for bit from the generators alone: tests/test_envs.py;
    restoring MuJoCo's whole integration state as well changed nothing there)."""
    return {"rngs": [part.np_random.bit_generator.state for part in _env_parts(env)]}


def restore_env_state(env: gym.Env, state: dict) -> None:
    parts = _env_parts(env)
    if len(state["rngs"]) != len(parts):
        raise ValueError(f"an env state of {len(state['rngs'])} generators does not fit this env ({len(parts)})")
    for part, rng in zip(parts, state["rngs"]):
        part.np_random.bit_generator.state = rng


def check_goal_env(env: gym.Env, env_id: str) -> None:
    space = env.observation_space
    needed = ("observation", "achieved_goal", "desired_goal")
    if not isinstance(space, gym.spaces.Dict) or any(k not in space.spaces for k in needed):
        raise EnvSpecError(
            f"{env_id} is not goal-conditioned: expected a Dict observation space with keys {needed}, got {space}"
        )
    if not callable(getattr(env.unwrapped, "compute_reward", None)):
        raise EnvSpecError(
            f"{env_id} is not goal-conditioned: env.unwrapped.compute_reward(achieved, desired, info) is missing"
        )
    if not isinstance(env.action_space, gym.spaces.Box):
        raise EnvSpecError(f"{env_id}: DDPG needs a continuous (Box) action space, got {env.action_space}")
    if env.spec is None or env.spec.max_episode_steps is None:
        raise EnvSpecError(f"{env_id}: expected a time limit (spec.max_episode_steps)")


def episode_success(info: dict) -> float:
    """The env's own verdict on a step: Fetch and Hand report info["is_success"], the mazes info["success"]."""
    for key in ("is_success", "success"):
        if key in info:
            return float(info[key])
    return 0.0


def probe_rewards(
    compute_reward: Callable, goal: np.ndarray, other_goals: Callable[[], np.ndarray] | None = None, tries: int = 10
) -> tuple[float, float]:
    """(reward of reaching `goal`, reward of missing it), read from the env's reward function, so that nothing
    assumes Fetch's -1/0 (the mazes give 0/1). A miss is first looked for 1e3 away from the goal; where that is
    no miss (a Hand goal's quaternion part, shifted, is no orientation at all), among goals `other_goals()`
    draws, as the env's own goal sampler does."""
    goal = np.asarray(goal, np.float64)

    def reward(achieved: np.ndarray) -> float:
        # A batch of 2 (some envs' batched rewards break on batches of 1); + 0.0 turns Fetch's -0.0 into 0.0.
        return float(compute_reward(np.stack([achieved, goal]), np.stack([goal, goal]), None)[0]) + 0.0

    success = reward(goal)
    candidates = [goal + 1e3]
    if other_goals is not None:
        candidates += [lambda: np.asarray(other_goals(), np.float64)] * tries
    for candidate in candidates:
        failure = reward(candidate() if callable(candidate) else candidate)
        if failure != success:
            return success, failure
    raise EnvSpecError(
        f"the env's compute_reward gives {success} at the goal, 1e3 away from it and at {tries} other "
        f"goals: not a sparse goal reward"
    )


def probe_success_radius(
    compute_reward: Callable, goal: np.ndarray, reward_success: float, far: float = 1e3, iterations: int = 60
) -> float:
    """The largest distance from `goal`, along its first axis, that the reward still counts as reached
    (bisection; a reward that counts within a Euclidean radius gives that radius)."""
    goal = np.asarray(goal, np.float64)
    axis = np.zeros_like(goal)
    axis[0] = 1.0
    near, away = 0.0, far
    for _ in range(iterations):
        mid = 0.5 * (near + away)
        reward = float(compute_reward((goal + mid * axis)[None], goal[None], None)[0])
        near, away = (mid, away) if reward == reward_success else (near, mid)
    return float(f"{near:.9g}")  # 0.45, not the 0.44999999999999984 that float steps leave


def env_info(env: gym.Env) -> GoalEnvInfo:
    space = env.observation_space
    high = env.action_space.high
    if not np.allclose(high, high.flat[0]) or not np.allclose(env.action_space.low, -high):
        raise EnvSpecError(f"{env.spec.id}: expected a symmetric action box [-u, u], got {env.action_space}")
    unwrapped = env.unwrapped
    goal_dim = int(space["desired_goal"].shape[0])
    # A goal the env itself produced (after a reset), so that structured goals (the Hand's quaternions) make
    # sense to its reward; zeros for an env not reset yet.
    goal = np.asarray(getattr(unwrapped, "goal", np.zeros(goal_dim)), np.float64).reshape(-1)
    if goal.shape != (goal_dim,):
        goal = np.zeros(goal_dim)
    success, failure = probe_rewards(unwrapped.compute_reward, goal, getattr(unwrapped, "_sample_goal", None))
    threshold = getattr(unwrapped, "distance_threshold", None)
    if threshold is None:  # the mazes hard-code their 0.45 inside compute_reward
        threshold = probe_success_radius(unwrapped.compute_reward, goal, success)
    # The Hand: a position + quaternion goal, judged on orientation (and on position unless ignored).
    rotation = getattr(unwrapped, "rotation_threshold", None)
    judges_rotation = goal_dim == 7 and rotation is not None and getattr(unwrapped, "target_rotation", None) != "ignore"
    return GoalEnvInfo(
        env_id=env.spec.id,
        obs_dim=int(space["observation"].shape[0]),
        goal_dim=goal_dim,
        action_dim=int(env.action_space.shape[0]),
        max_u=float(high.flat[0]),
        max_episode_steps=int(env.spec.max_episode_steps),
        distance_threshold=float(threshold),
        compute_reward=unwrapped.compute_reward,
        reward_success=success,
        reward_failure=failure,
        rotation_threshold=float(rotation) if judges_rotation else None,
        ignore_position=judges_rotation and getattr(unwrapped, "target_position", None) == "ignore",
    )
