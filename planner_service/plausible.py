"""The planner's plausible-goal box (hp_common.goal_bounds, shared with the worker's check of subgoal replies)."""

from hp_common.goal_bounds import ABS_LIMIT, LEARN_EPISODES, MARGIN, GoalBounds

__all__ = ["ABS_LIMIT", "LEARN_EPISODES", "MARGIN", "GoalBounds"]
