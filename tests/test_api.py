"""hindsight_planner's loaders: a worker checkpoint's policy acts as the worker's test policy does, a planner
checkpoint plans as the live service does for the same weights, and a bad checkpoint is named with its fault."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import wait_for
from trained_checkpoints import (
    TASK,
    planner_config,
    reach_episode,
    train_planner,
    train_worker,
)

from hindsight_planner import CheckpointError, load_planner, load_policy

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def worker_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("run") / "worker-0"
    train_worker(run_dir)
    return run_dir.parent  # laid out as hp-run leaves it: <run>/worker-0/checkpoint


def test_the_policy_acts_as_the_workers_test_policy(worker_run):
    from agent_worker import checkpoint
    from agent_worker.__main__ import EvalConfig, eval_worker_config
    from agent_worker.loop import Worker

    ckpt = worker_run / "worker-0" / "checkpoint"
    # A run directory, a worker's run directory and the checkpoint itself are the same policy.
    policies = [load_policy(p) for p in (worker_run, worker_run / "worker-0", ckpt)]
    assert {p.source for p in policies} == {ckpt}
    policy = policies[0]
    assert (policy.env, policy.obs_dim, policy.goal_dim, policy.action_dim, policy.max_action) == (TASK, 10, 3, 4, 1.0)
    worker = Worker(eval_worker_config(checkpoint.load_meta(ckpt), EvalConfig(checkpoint=ckpt, episodes=1)))
    worker.agent.load_state(checkpoint.load_policy(ckpt))
    rng = np.random.default_rng(0)
    # Observations far outside the normaliser's range too (clipped at 200, then at +-5 normalised).
    obs = (rng.standard_normal((1000, 10)) * np.geomspace(0.1, 400, 1000)[:, None]).astype(np.float32)
    goals = (rng.standard_normal((1000, 3)) * 2).astype(np.float32)
    actions = policy.act({"observation": obs, "desired_goal": goals, "achieved_goal": goals})
    np.testing.assert_allclose(actions, worker.agent.act(obs, goals, rng), rtol=0, atol=1e-6)
    assert actions.dtype == np.float32 and np.abs(actions).max() <= 1.0 and np.abs(actions).std() > 0
    # One observation, and a subgoal in place of the desired goal.
    one = policy.act({"observation": obs[0], "desired_goal": goals[0]}, goal=goals[1])
    np.testing.assert_allclose(one, worker.agent.act(obs[:1], goals[1:2], rng)[0], atol=1e-6)
    with pytest.raises(ValueError, match="observations of size 10 and goals of size 3"):
        policy.act({"observation": np.zeros(11), "desired_goal": np.zeros(3)})


def test_a_missing_corrupt_or_foreign_policy_checkpoint_is_named_with_what_is_wrong(worker_run, tmp_path):
    with pytest.raises(CheckpointError, match="no such file"):
        load_policy(tmp_path / "nowhere")
    with pytest.raises(CheckpointError, match="no worker checkpoint here"):
        load_policy(tmp_path)
    ckpt = tmp_path / "ckpt"
    shutil.copytree(worker_run / "worker-0" / "checkpoint", ckpt)
    # Only meta.json and policy.pt are read: the training state and the replay may be anything, or gone.
    (ckpt / "training.pt").write_bytes(b"not a torch file")
    (ckpt / "replay.npz").unlink()
    assert load_policy(ckpt).source == ckpt
    (ckpt / "policy.pt").write_bytes((ckpt / "policy.pt").read_bytes()[:200])  # torn
    with pytest.raises(CheckpointError, match=r"policy\.pt: unreadable or corrupt") as err:
        load_policy(ckpt)
    assert err.value.path == ckpt / "policy.pt"
    (ckpt / "policy.pt").unlink()
    with pytest.raises(CheckpointError, match=r"policy\.pt: missing"):
        load_policy(ckpt)
    # FetchReach's weights beside FetchPush's meta data: the shapes do not fit.
    shutil.copyfile(worker_run / "worker-0" / "checkpoint" / "policy.pt", ckpt / "policy.pt")
    meta = json.loads((ckpt / "meta.json").read_text())
    (ckpt / "meta.json").write_text(json.dumps({**meta, "env": "FetchPush-v4", "obs_dim": 25}))
    with pytest.raises(
        CheckpointError,
        match=r"policy\.pt: its actor maps 13 inputs to 4 actions, but meta\.json "
        r"says FetchPush-v4: observation 25 \+ goal 3",
    ):
        load_policy(ckpt)
    (ckpt / "meta.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"meta\.json: not valid JSON"):
        load_policy(ckpt)


def test_the_planner_plans_as_the_live_service_does_for_the_same_weights(port, client_session_factory, tmp_path):
    from planner_service.service import PlannerService
    from protocol.client import PlannerClient

    root = tmp_path / "planner"
    trained = train_planner(port, root, client_session_factory)
    assert trained["ready"] and trained["train_steps"] >= 100
    planner = load_planner(root, TASK)
    assert (planner.k, planner.goal_dim, planner.train_steps) == (4, 3, trained["train_steps"])
    rng = np.random.default_rng(7)
    pairs = [reach_episode(rng) for _ in range(20)]
    starts = np.stack([p[0][0] for p in pairs])
    goals = np.stack([p[1] for p in pairs])
    offline = np.stack([planner.plan(s, g) for s, g in zip(starts, goals)])  # one at a time, as the queries below
    assert offline.shape == (20, 4, 3)
    # A batch is one forward pass: the same plans but for float32 rounding (so are the service's batches).
    np.testing.assert_allclose(planner.plan(starts, goals), offline, rtol=0, atol=1e-5)
    # The service restarted from the same checkpoint (the way hp-run restarts it), over Zenoh.
    with PlannerService(planner_config(port, root)) as svc:
        client = PlannerClient(client_session_factory(port), TASK, timeout_s=2.0)
        assert wait_for(lambda: svc.tasks[TASK].planner is not None and svc.tasks[TASK].planner.ready, 10)
        live = [client.plan(s, g) for s, g in zip(starts, goals)]
        client.close()
    assert all(p is not None and p.model_version == planner.train_steps for p in live)
    np.testing.assert_array_equal(np.stack([p.subgoals for p in live]), offline)
    # The reversed decoding the service ran with travels in the checkpoint: decoded the other way, other plans.
    forward = load_planner(root, TASK, reverse_decoding=False).plan(starts, goals)
    assert np.abs(forward - offline).max() > 1e-3
    with pytest.raises(ValueError, match="trained for k=4, not k=2"):
        planner.plan(starts[0], goals[0], k=2)
    with pytest.raises(ValueError, match="plans between goals of size 3"):
        planner.plan(np.zeros(7), np.zeros(7))


def test_a_missing_corrupt_or_foreign_planner_checkpoint_is_named_with_what_is_wrong(tmp_path):
    import torch

    from planner_service.planner import PlannerSettings, TaskPlanner

    with pytest.raises(CheckpointError, match="no such file"):
        load_planner(tmp_path / "nowhere", TASK)
    with pytest.raises(CheckpointError, match=f"no planner checkpoint of {TASK} here"):
        load_planner(tmp_path, TASK)
    state = TaskPlanner(PlannerSettings(goal_dim=3, buffer_episodes=10)).state_dict()
    (tmp_path / "FetchPush-v4").mkdir()
    torch.save({"planner": state, "task": "FetchPush-v4"}, tmp_path / "FetchPush-v4" / "planner.pt")
    with pytest.raises(CheckpointError, match=f"no planner checkpoint of {TASK} here.*it holds FetchPush-v4"):
        load_planner(tmp_path, TASK)
    assert load_planner(tmp_path).task == "FetchPush-v4"  # the only task there
    with pytest.raises(CheckpointError, match="is the planner of FetchPush-v4, not of FetchReach-v4"):
        load_planner(tmp_path / "FetchPush-v4" / "planner.pt", TASK)
    (tmp_path / "FetchPush-v4" / "planner.pt").write_bytes(b"PK\x03\x04 torn")
    with pytest.raises(CheckpointError, match=r"FetchPush-v4/planner\.pt: unreadable or corrupt"):
        load_planner(tmp_path, "FetchPush-v4")
    # A 7-D planner's weights under 3-D settings.
    hand = TaskPlanner(PlannerSettings(goal_dim=7, buffer_episodes=10)).state_dict()
    torch.save({"planner": {**state, "model": hand["model"]}}, tmp_path / "FetchPush-v4" / "planner.pt")
    with pytest.raises(CheckpointError, match="its network takes goals of size 7, its settings say 3"):
        load_planner(tmp_path, "FetchPush-v4")


def test_an_episode_is_played_on_the_env_as_the_policy_was_trained_on(worker_run):
    import dataclasses

    from hindsight_planner import make_env, run_episode

    policy = load_policy(worker_run)
    assert (policy.ant_gear, policy.end_on_flip, policy.subgoal_threshold_factor) == (None, False, 2.0)
    episode = run_episode(policy, seed=3)
    assert episode.steps == 50 and episode.subgoals.shape == (0, 3) and episode.subgoals_reached == 0
    assert isinstance(episode.success, bool) and episode.video is None
    # The same episode by hand: the policy's actions on make_env(policy)'s env, reset with the same seed.
    env = make_env(policy, seed=3)
    obs, _ = env.reset(seed=3)
    for _ in range(50):
        obs, _, _, _, info = env.step(policy.act(obs))
    assert bool(info["is_success"]) == episode.success
    np.testing.assert_array_equal(obs["desired_goal"].astype(np.float32), episode.desired_goal)
    # An ant policy's env is the ant it was trained on (its gear), not gymnasium's.
    ant = dataclasses.replace(policy, env="AntMazeU-v5", ant_gear=60.0, end_on_flip=True)
    gear = make_env(ant).unwrapped.ant_env.model.actuator_gear[:, 0]
    assert np.all(gear == 60.0)
