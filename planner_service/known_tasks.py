"""The goals of the envs this project's workers train on, so that no episode decides them for a known task.

A task's goal size and success thresholds fix how its episodes qualify and what its planner learns. For an
env in this table (or one given `goal_dim` with `--task-settings`), they come from here, and an episode that
says otherwise is rejected (`goal_size_mismatch`) or counted (`threshold_mismatch`), never taken as the
task's: a first episode with a wrong goal size cannot squat the name. Any other task still takes its goal size
and thresholds from its first episode, and the planner takes at most `--max-unknown-tasks` of those.

The values are what agent_worker.envs.env_info reads from each env (tests/test_planner_tasks.py checks them
against it); the planner itself imports no env."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TaskGoals:
    goal_dim: int
    distance_threshold: float
    rotation_threshold: float | None = None  # the Hand's orientation success angle (rad); None: no quaternion


_FETCH = TaskGoals(3, 0.05)
_MAZE = TaskGoals(2, 0.45)
_HAND = TaskGoals(7, 0.01, 0.1)  # position + quaternion; the Rotate* tasks judge orientation only

KNOWN_TASKS: dict[str, TaskGoals] = {
    **{
        f"{name}-v4": _FETCH
        for name in (
            "FetchReach",
            "FetchPush",
            "FetchSlide",
            "FetchPickAndPlace",
            "RestrictedFetchPush",
            "RestrictedFetchPushStraight",
        )
    },
    **{name: _MAZE for name in ("AntMazeU-v5", "AntMazeG-v5", "PointMazeU-v3", "PointMazeG-v3")},
    **{
        f"HandManipulate{name}-v1": _HAND
        for name in (
            "Block",
            "BlockFull",
            "BlockRotateZ",
            "BlockRotateParallel",
            "BlockRotateXYZ",
            "Egg",
            "EggFull",
            "EggRotate",
        )
    },
}
