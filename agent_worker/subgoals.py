"""The subgoal-switching rule of Algorithm 1 (step 7), as pure numpy.

The agent pursues goals[j]; when goals[j] is reached it moves on to goals[j + 1], at most
one switch per step. The last entry is always the final goal g and is never left (the env's
own success test, within delta, judges it). Subgoals count as reached within `factor` x the task's
thresholds: the paper loosens delta to 2 x delta for them (position, and for the Hand's quaternion goals
orientation too, q and -q being one orientation; hp_common.goal_geometry).
"""

from __future__ import annotations

import numpy as np

from hp_common.goal_geometry import GoalGeometry, reached


def goal_sequence(subgoals: np.ndarray | None, final_goal: np.ndarray) -> np.ndarray:
    """[g_1, ..., g_k, g]: the planner's subgoals followed by the final goal, shape (k+1, d)."""
    final_goal = np.asarray(final_goal, np.float32).reshape(1, -1)
    if subgoals is None or len(subgoals) == 0:
        return final_goal
    subgoals = np.asarray(subgoals, np.float32).reshape(-1, final_goal.shape[1])
    return np.concatenate([subgoals, final_goal], axis=0)


def advance_subgoal(
    index: int, achieved_goal: np.ndarray, goals: np.ndarray, geometry: GoalGeometry, factor: float = 2.0
) -> int:
    """Index of the goal to pursue after observing `achieved_goal`: index or index + 1."""
    last = len(goals) - 1
    if index >= last:
        return last
    if reached(achieved_goal, goals[index], geometry, factor):
        return index + 1
    return index
