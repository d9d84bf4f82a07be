"""Goal geometry (hp_common.goal_geometry): positions by distance, orientations by the angle between them
with q and -q one orientation, the planner's sign convention, and the moved-or-turned rule. Pure numpy."""

import numpy as np

from hp_common.goal_geometry import GoalGeometry, canonical, goal_errors, moved, reached, rotation_angle

HAND = GoalGeometry(3, 0.01, rotation_threshold=0.1)


def random_quats(rng, n):
    q = rng.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def quat_mul(a, b):
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def test_the_angle_is_that_of_the_relative_rotation_and_blind_to_the_sign():
    rng = np.random.default_rng(0)
    q = random_quats(rng, 200)
    angle = rng.uniform(0, np.pi, 200)
    axis = rng.standard_normal((200, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    turn = np.concatenate([np.cos(angle / 2)[:, None], np.sin(angle / 2)[:, None] * axis], axis=1)
    turned = quat_mul(turn, q)
    np.testing.assert_allclose(rotation_angle(turned, q), angle, atol=1e-6)
    np.testing.assert_allclose(rotation_angle(-turned, q), angle, atol=1e-6)  # the double cover
    np.testing.assert_allclose(rotation_angle(q, -q), 0.0, atol=1e-6)
    assert rotation_angle(q, q).max() < 1e-6 and rotation_angle(turned, q).max() <= np.pi + 1e-9


def test_reached_within_factor_times_both_thresholds():
    g = np.concatenate([[1.0, 0.9, 0.2], [1.0, 0, 0, 0]])
    half_turn = lambda a: np.array([np.cos(a / 2), 0, np.sin(a / 2), 0])  # noqa: E731
    at = lambda dp, a: np.concatenate([g[:3] + [0, dp, 0], half_turn(a)])  # noqa: E731
    minus_q = np.concatenate([at(0.005, 0.05)[:3], -half_turn(0.05)])  # the first one, its quaternion as -q
    batch = np.stack([at(0.005, 0.05), at(0.015, 0.05), at(0.005, 0.15), minus_q])
    np.testing.assert_array_equal(reached(batch, g, HAND), [True, False, False, True])
    np.testing.assert_array_equal(reached(batch, g, HAND, factor=2.0), [True, True, True, True])
    distance, angle = goal_errors(batch, g, HAND)
    np.testing.assert_allclose(distance, [0.005, 0.015, 0.005, 0.005], atol=1e-12)
    np.testing.assert_allclose(angle, [0.05, 0.05, 0.15, 0.05], atol=1e-9)


def test_position_goals_ignore_nothing_and_have_no_angle():
    fetch = GoalGeometry(3, 0.05)
    distance, angle = goal_errors(np.array([[0.03, 0.04, 0.0]]), np.zeros(3), fetch)
    assert np.allclose(distance, 0.05) and np.all(angle == 0)
    assert reached(np.array([0.03, 0.04, 0.0]), np.zeros(3), fetch)
    assert GoalGeometry.for_goal_size(7, 0.05) == GoalGeometry(7, 0.05)  # no rotation threshold: all position
    assert GoalGeometry.for_goal_size(7, 0.01, 0.1).has_rotation


def test_moved_or_turned_more_than_twice_the_thresholds():
    still = np.tile(np.concatenate([[1.0, 0.9, 0.2], [1.0, 0, 0, 0]]), (11, 1))
    assert not moved(still, HAND)
    shifted = still.copy()
    shifted[-1, 0] += 0.025  # 2.5 cm > 2 x 1 cm
    assert moved(shifted, HAND)
    turned = still.copy()
    turned[5, 3:] = [np.cos(0.15), 0, 0, np.sin(0.15)]  # 0.3 rad > 2 x 0.1 at one step
    assert moved(turned, HAND)
    flipped = still.copy()
    flipped[3:, 3:] *= -1  # the same orientation written as -q: not a turn
    assert not moved(flipped, HAND)
    assert not moved(turned, GoalGeometry(3, 0.01, 0.1, ignore_position=True), factor=3.0)  # 0.3 rad = 3 x 0.1


def test_canonical_quaternions_are_unit_with_w_non_negative():
    rng = np.random.default_rng(1)
    goals = np.concatenate([rng.standard_normal((50, 3)), 3.0 * random_quats(rng, 50)], axis=1)
    goals[0, 3:] = 0.0
    out = canonical(goals, HAND)
    np.testing.assert_allclose(np.linalg.norm(out[:, 3:], axis=1), 1.0, atol=1e-6)
    assert np.all(out[:, 3] >= 0) and np.array_equal(out[0, 3:], [1, 0, 0, 0])
    np.testing.assert_array_equal(out[:, :3], goals[:, :3].astype(np.float32))
    assert np.allclose(rotation_angle(out[1:, 3:], goals[1:, 3:]), 0.0, atol=1e-3)  # the same orientations
    np.testing.assert_array_equal(canonical(goals[:, :3], GoalGeometry(3, 0.05)), goals[:, :3].astype(np.float32))
    np.testing.assert_array_equal(canonical(goals, GoalGeometry(3, 0.01)), out)  # the quaternion part, threshold or not
