"""Env ids: the Fetch tasks out of the box, our restricted push, clear errors otherwise; env state that a
checkpoint carries."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from agent_worker.envs import EnvSpecError, env_info, env_state, make_env, restore_env_state
from hp_common.goal_geometry import GoalGeometry, reached


@pytest.mark.parametrize("env_id", ["FetchReach-v4", "FetchPush-v4", "FetchSlide-v4", "FetchPickAndPlace-v4"])
def test_fetch_tasks_have_the_goal_interface(env_id):
    info = env_info(make_env(env_id, seed=0))
    assert info.goal_dim == 3 and info.max_episode_steps == 50 and info.distance_threshold == 0.05
    r = info.compute_reward(np.zeros((4, 3)), np.array([[0, 0, 0.01]] * 2 + [[1, 0, 0]] * 2), None)
    np.testing.assert_array_equal(r, [0, 0, -1, -1])


def test_unknown_env_id_names_what_was_expected():
    with pytest.raises(EnvSpecError, match="unknown env id 'FetchTeleport-v4'.*FetchPush-v4"):
        make_env("FetchTeleport-v4")


def test_pen_tasks_are_refused_with_the_reason():
    with pytest.raises(EnvSpecError, match="batched compute_reward for the Pen tasks is wrong"):
        make_env("HandManipulatePenRotate-v1")


def test_env_without_goal_interface_is_rejected():
    with pytest.raises(EnvSpecError, match="not goal-conditioned.*achieved_goal"):
        make_env("Pendulum-v1")


def test_restricted_push_fixed_start_goals_on_a_far_segment():
    env = make_env("RestrictedFetchPush-v4", seed=0)
    starts, goals = [], []
    for _ in range(20):
        obs, _ = env.reset()
        starts.append(obs["achieved_goal"])
        goals.append(obs["desired_goal"])
    starts, goals = np.array(starts), np.array(goals)
    assert np.ptp(starts, axis=0).max() < 1e-6  # one fixed initial object position
    assert np.ptp(goals[:, 1]) < 1e-6 and np.ptp(goals[:, 0]) > 0.05  # a line segment along x
    assert np.linalg.norm(goals - starts, axis=1).min() > 0.2  # several block widths (5 cm) away


def test_restricted_push_straight_has_the_object_between_gripper_and_goals():
    env = make_env("RestrictedFetchPushStraight-v4", seed=0)
    for _ in range(5):
        obs, _ = env.reset()
        gripper_y, object_y, goal_y = obs["observation"][1], obs["achieved_goal"][1], obs["desired_goal"][1]
        assert gripper_y < object_y < goal_y
        assert np.linalg.norm(obs["desired_goal"] - obs["achieved_goal"]) > 0.2


@pytest.mark.parametrize("env_id", ["RestrictedFetchPush-v4", "RestrictedFetchPushStraight-v4"])
def test_a_scripted_pusher_reaches_the_restricted_goals_in_one_episode(env_id):
    """The restricted tasks are hard to explore, not impossible: a hand-written pusher (which goes
    round the block where it has to) reaches most goals within the 50 steps."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from scripted_push import run_episode

    env = make_env(env_id)
    successes = [run_episode(env, seed)[0] for seed in range(10)]
    assert sum(successes) >= 7, successes


def test_hand_tasks_read_their_geometry_from_the_env():
    """A Hand goal shifted by 1e3 is no orientation (its reward calls it reached): the miss is found among the
    env's own goal draws. T = 100 gives gamma 0.99."""
    info = env_info(make_env("HandManipulateBlockRotateZ-v1", seed=0))
    assert info.goal_dim == 7 and (info.reward_failure, info.reward_success) == (-1.0, 0.0)
    assert info.max_episode_steps == 100 and info.default_gamma == 0.99 and info.distance_threshold == 0.01
    # Judged on orientation alone (its target position is "ignore"), within 0.1 rad.
    assert info.geometry == GoalGeometry(3, 0.01, rotation_threshold=0.1, ignore_position=True)
    full = env_info(make_env("HandManipulateBlockFull-v1", seed=0)).geometry
    assert full == GoalGeometry(3, 0.01, rotation_threshold=0.1, ignore_position=False)
    assert env_info(make_env("FetchPush-v4", seed=0)).geometry == GoalGeometry(3, 0.05)


def _turned(q: np.ndarray, angle: float, axis: np.ndarray) -> np.ndarray:
    """q followed by a turn of `angle` about `axis` (w, x, y, z); for a small angle the result keeps q's sign."""
    w1, v1 = q[0], q[1:]
    w2, v2 = np.cos(angle / 2), np.sin(angle / 2) * axis / np.linalg.norm(axis)
    return np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])


@pytest.mark.parametrize(
    "env_id",
    [
        "HandManipulateBlockRotateZ-v1",
        "HandManipulateBlockRotateParallel-v1",
        "HandManipulateBlockRotateXYZ-v1",
        "HandManipulateBlockFull-v1",
        "HandManipulateEggFull-v1",
    ],
)
def test_the_hand_geometry_calls_reached_what_the_env_rewards(env_id):
    """Subgoal switching judges a Hand goal as the env's reward does: the same position rule (ignored or within
    0.01) and the whole rotation, z included (the Parallel tasks judge z too: gymnasium-robotics sets
    ignore_z_target_rotation for the Pen tasks only). Achieved goals are the env's own goals moved up to 0.02 m
    and turned up to 0.2 rad, about z or any axis, so about half are reached; same sign, as the env's verdict
    differs from ours only on the far side of the double cover."""
    env = make_env(env_id, seed=0)
    unwrapped, geometry = env.unwrapped, env_info(env).geometry
    rng = np.random.default_rng(0)
    desired, achieved = [], []
    for i in range(400):
        goal = np.asarray(unwrapped._sample_goal(), np.float64)
        axis = np.array([0.0, 0.0, 1.0]) if i % 2 else rng.normal(size=3)
        offset = rng.normal(size=3)
        moved = np.concatenate(
            [
                goal[:3] + rng.uniform(0, 0.02) * offset / np.linalg.norm(offset),
                _turned(goal[3:], rng.uniform(0, 0.2), axis),
            ]
        )
        desired.append(goal)
        achieved.append(moved)
    desired, achieved = np.stack(desired), np.stack(achieved)
    env_reached = unwrapped.compute_reward(achieved, desired, None) == 0
    ours = reached(achieved, desired, geometry)
    assert 0.2 < env_reached.mean() < 0.8, env_reached.mean()  # the sample straddles the thresholds
    np.testing.assert_array_equal(ours, env_reached)


def _episodes(env, n: int, seed: int) -> list[np.ndarray]:
    """n whole episodes under seeded random actions: every observation and goal, stacked."""
    rng, out = np.random.default_rng(seed), []
    for _ in range(n):
        obs, _ = env.reset()
        rows = [np.concatenate([obs["observation"], obs["desired_goal"]])]
        while True:
            obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
            rows.append(np.concatenate([obs["observation"], obs["desired_goal"]]))
            if terminated or truncated:
                break
        out.append(np.stack(rows))
    return out


@pytest.mark.parametrize("env_id", ["FetchPush-v4", "PointMazeG-v3", "AntMazeU-v5", "HandManipulateBlockRotateZ-v1"])
def test_an_env_state_taken_between_episodes_makes_another_env_play_the_same_next_episodes(env_id):
    played = make_env(env_id, seed=0)
    _episodes(played, 1, seed=1)  # a whole episode behind it: the physics is not at its initial state
    state = json.loads(json.dumps(env_state(played)))  # as a checkpoint's meta.json holds it
    expected = _episodes(played, 2, seed=2)

    other = make_env(env_id, seed=123)
    assert not np.array_equal(_episodes(other, 1, seed=2)[0][0], expected[0][0])  # another seed: another start
    restore_env_state(other, state)
    for a, b in zip(_episodes(other, 2, seed=2), expected):
        np.testing.assert_array_equal(a, b)


def test_an_env_state_of_another_env_is_refused():
    with pytest.raises(ValueError, match="does not fit this env"):
        restore_env_state(make_env("FetchPush-v4", seed=0), env_state(make_env("PointMazeU-v3", seed=0)))
