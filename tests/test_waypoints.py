import numpy as np
import pytest

from hp_common.goal_geometry import GoalGeometry, moved
from planner_service import waypoints as wp


def test_time_sample_equal_intervals_excluding_ends():
    assert wp.time_sample_indices(50, 4).tolist() == [10, 20, 30, 40]
    assert wp.time_sample_indices(10, 1).tolist() == [5]
    idx = wp.time_sample_indices(7, 3)
    assert idx.tolist() == [1, 3, 5]  # floor(7/4 * i)
    assert (idx > 0).all() and (idx < 7).all()


def test_time_sample_picks_those_rows():
    ag = np.arange(51, dtype=np.float32)[:, None].repeat(3, 1)
    assert wp.time_sample(ag, 4)[:, 0].tolist() == [10, 20, 30, 40]


def test_route_sample_straight_line_constant_speed_is_equally_spaced():
    T, k = 100, 4
    ag = np.stack([np.linspace(0, 1, T + 1), np.zeros(T + 1)], 1)
    idx = wp.route_sample_indices(ag, k)
    assert idx.tolist() == [20, 40, 60, 80]  # the reference's off-by-one would give 19, 39, ...
    pts = wp.route_sample(ag, k)
    np.testing.assert_allclose(pts[:, 0], [0.2, 0.4, 0.6, 0.8], atol=1e-6)


def test_route_sample_unaffected_by_a_pause():
    # Move 0 -> 1 along x in 50 steps, pause 100 steps at x=0.5 in the middle.
    first = np.linspace(0, 0.5, 26)
    pause = np.full(100, 0.5)
    second = np.linspace(0.5, 1.0, 26)[1:]
    x = np.concatenate([first, pause, second])
    ag = np.stack([x, np.zeros_like(x)], 1)
    pts = wp.route_sample(ag, 4)
    np.testing.assert_allclose(pts[:, 0], [0.2, 0.4, 0.6, 0.8], atol=1e-6)
    # time-sample, in contrast, is dominated by the pause
    assert np.sum(np.isclose(wp.time_sample(ag, 4)[:, 0], 0.5)) >= 2


def test_route_sample_first_reaching_index():
    # Path lengths per step: 1, 1, 1, 1 -> total 4, k=1 -> cut at 2 -> first index with cum >= 2 is 2.
    ag = np.array([[0.0], [1.0], [2.0], [3.0], [4.0]])
    assert wp.route_sample_indices(ag, 1).tolist() == [2]
    # Uneven: one big jump at step 0 -> cut at half reached right after the jump.
    ag = np.array([[0.0], [3.0], [3.5], [4.0]])
    assert wp.route_sample_indices(ag, 1).tolist() == [1]


def test_route_sample_zero_length_falls_back_to_time():
    ag = np.zeros((21, 3))
    assert wp.route_sample_indices(ag, 4).tolist() == wp.time_sample_indices(20, 4).tolist()


def test_label_row_layout():
    ag = np.arange(11, dtype=np.float32)[:, None]
    row = wp.label_row(ag, 4, "time")
    assert row.shape == (6, 1)
    assert row[:, 0].tolist() == [0, 10, 2, 4, 6, 8]


def test_qualified_filter():
    fetch = GoalGeometry(3, 0.05)
    still = np.zeros((51, 3))
    assert not moved(still, fetch)
    small = still.copy()
    small[10:, 0] = 0.09  # moved less than 2 x 0.05
    assert not moved(small, fetch)
    big = still.copy()
    big[30, 1] = 0.11  # moved away and back: the max distance counts
    assert moved(big, fetch)
    assert not moved(big, fetch, factor=3.0)
    quat = np.zeros((5, 7))
    quat[:, 3] = 1.0
    quat[2, 4:] = 5.0  # a huge "distance" in the quaternion part only
    assert not moved(quat, GoalGeometry(3, 0.05))  # a 7-D goal without a rotation threshold: position only


def test_rho_is_distance_over_completion_time_not_episode_length():
    plane = GoalGeometry(2, 0.05)
    ag = np.stack([np.linspace(0, 1, 11), np.zeros(11)], 1)
    assert wp.completion_step(ag, plane) == 10 and wp.rho(ag, plane) == pytest.approx(0.1)
    # The same 1 m in 10 steps, then 40 steps of waiting at the end: completed at step 10, not 50.
    waits = np.concatenate([ag, np.tile(ag[-1:], (40, 1))])
    assert wp.completion_step(waits, plane) == 10 and wp.rho(waits, plane) == pytest.approx(0.1)
    # Within delta of the end counts as arrived: 0.96 m at step 9 is 0.04 from the end
    near = ag.copy()
    near[9, 0] = 0.96
    assert wp.completion_step(near, plane) == 9
    still = np.zeros((5, 2))
    assert wp.completion_step(still, plane) == 1 and wp.rho(still, plane) == 0.0


def test_rho_of_a_turn_counts_the_angle_in_thresholds():
    hand = GoalGeometry(3, 0.01, rotation_threshold=0.1)
    t = np.linspace(0, 0.5, 5)[:, None]  # 0.5 rad about z in 4 steps of 0.125 (> the 0.1 threshold)
    ag = np.concatenate([np.tile([1.0, 0.9, 0.2], (5, 1)), np.cos(t / 2), 0 * t, 0 * t, np.sin(t / 2)], axis=1)
    assert wp.completion_step(ag, hand) == 4
    assert wp.rho(ag, hand) == pytest.approx(0.5 * (0.01 / 0.1) / 4)


def test_bad_arguments():
    with pytest.raises(ValueError):
        wp.time_sample_indices(0, 4)
    with pytest.raises(ValueError):
        wp.sample_waypoints(np.zeros((5, 2)), 2, "bogus")
