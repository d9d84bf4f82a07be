"""Algorithm 1, step 7: switch to the next subgoal once the current one is reached."""

import numpy as np

from agent_worker.subgoals import advance_subgoal, goal_sequence
from hp_common.goal_geometry import GoalGeometry

FETCH = GoalGeometry(3, 0.05)  # switching at 2 x 0.05 = 0.1
PLANE = GoalGeometry(2, 0.05)


def test_goal_sequence_ends_with_final_goal():
    g = np.array([1.0, 1.0, 1.0])
    seq = goal_sequence(np.zeros((4, 3)), g)
    assert seq.shape == (5, 3) and (seq[-1] == g).all()
    assert goal_sequence(None, g).shape == (1, 3)
    assert goal_sequence(np.zeros((0, 3)), g).shape == (1, 3)


def test_switches_within_threshold_one_step_at_a_time():
    goals = goal_sequence(np.array([[0.1, 0, 0], [0.1, 0, 0], [0.3, 0, 0]]), np.array([1.0, 0, 0]))
    at_first = np.array([0.1, 0.0, 0.0])
    # Two subgoals are reached by the same point, but only one switch happens per step.
    assert advance_subgoal(0, at_first, goals, FETCH) == 1
    assert advance_subgoal(1, at_first, goals, FETCH) == 2
    assert advance_subgoal(2, at_first, goals, FETCH) == 2  # 0.2 away from the third
    assert advance_subgoal(2, np.array([0.25, 0, 0]), goals, FETCH) == 3
    # The final goal is never left, even when reached.
    assert advance_subgoal(3, np.array([1.0, 0, 0]), goals, FETCH) == 3


def test_threshold_is_inclusive_and_euclidean():
    goals = goal_sequence(np.array([[0.0, 0.0]]), np.array([5.0, 5.0]))
    assert advance_subgoal(0, np.array([0.06, 0.08]), goals, PLANE) == 1  # distance exactly 2 x 0.05
    assert advance_subgoal(0, np.array([0.07, 0.08]), goals, PLANE) == 0


HAND = GoalGeometry(3, 0.01, rotation_threshold=0.1)  # switching at 2 x 0.01 m and 2 x 0.1 rad


def quat_z(angle):  # a rotation about z, (w, x, y, z)
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


def test_a_hand_subgoal_needs_position_and_orientation_and_q_is_minus_q():
    sub = np.concatenate([[1.0, 0.9, 0.2], quat_z(0.5)])
    goals = goal_sequence(sub[None], np.concatenate([[1.0, 0.9, 0.2], quat_z(1.5)]))
    near = lambda dpos, angle, sign=1.0: np.concatenate([sub[:3] + [dpos, 0, 0], sign * quat_z(angle)])  # noqa: E731
    assert advance_subgoal(0, near(0.015, 0.5 + 0.15), goals, HAND) == 1  # 1.5 cm, 0.15 rad: both within 2 x
    assert advance_subgoal(0, near(0.015, 0.5 + 0.15, sign=-1.0), goals, HAND) == 1  # -q: the same orientation
    assert advance_subgoal(0, near(0.03, 0.5), goals, HAND) == 0  # position 3 cm off
    assert advance_subgoal(0, near(0.0, 0.5 + 0.25), goals, HAND) == 0  # 0.25 rad off
    rotate_only = GoalGeometry(3, 0.01, rotation_threshold=0.1, ignore_position=True)
    assert advance_subgoal(0, near(0.5, 0.5 + 0.15), goals, rotate_only) == 1  # RotateZ: position ignored
