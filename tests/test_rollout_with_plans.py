"""Rollouts with a planner in the loop (no Zenoh: a fake SubgoalSource stands in)."""

from dataclasses import dataclass

import numpy as np
import pytest

from agent_worker.config import StoredGoal, WorkerConfig
from agent_worker.ddpg import DDPGHyperParams
from agent_worker.envs import env_state
from agent_worker.loop import Worker
from agent_worker.rollout import run_episodes
from hp_common.goal_geometry import GoalGeometry


@dataclass
class FakePlan:
    subgoals: np.ndarray
    model_version: int


class StartIsFirstSubgoal:
    """Plans whose first subgoal is the start itself (reached at step 0) and whose second
    is far away (never reached): exactly one switch per episode."""

    def __init__(self, ready: bool = True):
        self.ready = ready
        self.calls = 0

    def plan_many(self, starts, goals):
        self.calls += 1
        if not self.ready:
            return [None] * len(starts)
        return [FakePlan(np.stack([s, s + 10.0]), model_version=7) for s in starts]


class RecordingSink:
    def __init__(self):
        self.episodes = []

    def publish_episode(self, achieved_goals, desired_goal, success, **extra):
        self.episodes.append((achieved_goals, desired_goal, success, extra))
        return len(self.episodes) - 1


TINY = dict(
    env="FetchReach-v4",
    cycles=1,
    updates=2,
    batch_size=16,
    test_episodes=2,
    ddpg=DDPGHyperParams(hidden=16),
    buffer_size=5_000,
    progress=False,
    tensorboard=False,
)


def test_subgoals_are_pursued_in_order_and_the_final_goal_stored():
    planner = StartIsFirstSubgoal()
    w = Worker(WorkerConfig(**TINY), planner=planner)
    batch = run_episodes(w.envs, w.agent, w.rng, planner=planner, subgoal_geometry=GoalGeometry(3, 0.05))
    assert planner.calls == 1 and batch.had_plan.all()
    assert (batch.subgoals_reached == 1).all()  # the start is reached, the far one never
    assert batch.plan_versions == [7, 7]
    for episode, g in zip(batch.episodes, batch.final_goals):
        assert len(episode) == 50
        np.testing.assert_array_equal(episode.desired_goals, np.tile(g, (50, 1)))  # Algorithm 1


def test_stored_goal_subgoal_stores_the_goal_being_pursued():
    planner = StartIsFirstSubgoal()
    w = Worker(WorkerConfig(**TINY), planner=planner)
    batch = run_episodes(
        w.envs, w.agent, w.rng, planner=planner, subgoal_geometry=GoalGeometry(3, 0.05), stored_goal=StoredGoal.SUBGOAL
    )
    for episode in batch.episodes:
        start = episode.achieved_goals[0]
        # step 0 switches from the start to the far subgoal before acting, and stays there
        np.testing.assert_allclose(episode.desired_goals, np.tile(start + 10.0, (50, 1)), atol=1e-5)


def test_no_plan_means_acting_on_the_final_goal():
    planner = StartIsFirstSubgoal(ready=False)
    w = Worker(WorkerConfig(**TINY), planner=planner)
    batch = run_episodes(
        w.envs, w.agent, w.rng, planner=planner, subgoal_geometry=GoalGeometry(3, 0.05), stored_goal=StoredGoal.SUBGOAL
    )
    assert not batch.had_plan.any() and (batch.subgoals_reached == 0).all() and batch.plan_versions == []
    for episode, g in zip(batch.episodes, batch.final_goals):
        np.testing.assert_array_equal(episode.desired_goals, np.tile(g, (50, 1)))


def test_epoch_publishes_every_episode_and_reports_planner_metrics():
    planner, sink = StartIsFirstSubgoal(), RecordingSink()
    w = Worker(WorkerConfig(**{**TINY, "cycles": 3}), planner=planner, sink=sink)
    m = w.train_epoch()
    assert len(sink.episodes) == 6 == m["episodes"] == m["episodes_published"]
    ag, g, success, extra = sink.episodes[0]
    assert ag.shape == (51, 3) and g.shape == (3,) and isinstance(success, bool)
    assert extra == {"had_plan": True, "subgoals_reached": 1, "distance_threshold": 0.05}  # the env's radius, declared
    assert m["plan_share"] == 1.0 and m["subgoals_reached"] == 1.0 and m["planner_version"] == 7
    assert m["test_plan_share"] == 1.0  # over its 2 test episodes
    # 3 training batches and 1 of test episodes asked for plans; the direct test episodes (without plans, on the
    # same starts and goals) did not
    assert "test_success_direct" in m and planner.calls == 3 + 1


@pytest.mark.parametrize("ready", [True, False])
def test_vanilla_and_hp_share_the_code_path(ready):
    """With the planner unavailable, a planner-on worker behaves exactly like planner-off."""
    cfg = WorkerConfig(**{**TINY, "seed": 3})
    off = Worker(cfg).train_epoch()
    on = Worker(cfg, planner=StartIsFirstSubgoal(ready=ready), sink=RecordingSink()).train_epoch()
    same = on["critic_loss"] == off["critic_loss"]
    assert same == (not ready)


@pytest.mark.parametrize("ready", [True, False])
def test_hp_tests_on_the_goals_a_her_run_of_its_seed_tests_on(ready):
    """The test episodes without plans replay the planned ones' starts and goals and leave the test envs where
    the planned ones did: an HP worker's test envs stay those of a HER worker of its seed, epoch after epoch
    (before, its direct episodes drew goals of their own, so the two runs tested on other goals from epoch 1)."""
    cfg = WorkerConfig(**{**TINY, "seed": 5, "test_episodes": 3})
    off = Worker(cfg)
    on = Worker(cfg, planner=StartIsFirstSubgoal(ready=ready), sink=RecordingSink())
    for _ in range(3):
        m_off, m_on = off.train_epoch(), on.train_epoch()
        assert [env_state(e) for e in on.test_envs] == [env_state(e) for e in off.test_envs]
        if not ready:  # no plans: the same policy on the same goals, twice
            assert m_on["test_success_direct"] == m_on["test_success"] == m_off["test_success"]
