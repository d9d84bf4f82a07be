"""Algorithm 1, step 7: switch to the next subgoal once the current one is reached."""
import numpy as np

from agent_worker.subgoals import advance_subgoal, goal_sequence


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
    assert advance_subgoal(0, at_first, goals, 0.1) == 1
    assert advance_subgoal(1, at_first, goals, 0.1) == 2
    assert advance_subgoal(2, at_first, goals, 0.1) == 2  # 0.2 away from the third
    assert advance_subgoal(2, np.array([0.25, 0, 0]), goals, 0.1) == 3
    # The final goal is never left, even when reached.
    assert advance_subgoal(3, np.array([1.0, 0, 0]), goals, 0.1) == 3


def test_threshold_is_inclusive_and_euclidean():
    goals = goal_sequence(np.array([[0.0, 0.0]]), np.array([5.0, 5.0]))
    assert advance_subgoal(0, np.array([0.06, 0.08]), goals, 0.1) == 1  # distance exactly 0.1
    assert advance_subgoal(0, np.array([0.07, 0.08]), goals, 0.1) == 0
