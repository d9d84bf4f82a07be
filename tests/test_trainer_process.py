"""The planner service's default: training in a child process (planner_service/trainer.py), with real Zenoh
sessions on 127.0.0.1. It must train what a training thread would, serve its weights, account for every
update, checkpoint the child's state, and survive the child's death."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import wait_for
from test_planner_service import TASK, service_config, task_stats, traj

from planner_service import checkpoint as ckpt
from planner_service.planner import PlannerSettings, TaskPlanner
from planner_service.seqtrack import SeqTracker
from planner_service.service import PlannerService
from protocol.client import PlannerClient

pytestmark = pytest.mark.timeout(180)


def process_config(port, **kw):
    # Normal priority: under the suite's parallel runners an idle-priority trainer may wait long for a core.
    return service_config(port, trainer="process", trainer_priority="normal", **kw)


def wait_trained(svc, task=TASK, timeout_s=60):
    """Idle: every owed update done and the served weights those of the last step."""

    def idle():
        st = task_stats(svc, task)
        tr = st.get("training") or {}
        return (
            svc.ingest.queue.empty()
            and st.get("pending_updates", 1) == 0
            and tr.get("updates_done") == tr.get("updates_owed")
            and st["model_version"] == st["train_steps"]
        )

    assert wait_for(idle, timeout_s)


def _ready_worker(svc, session, seed: int):
    """A worker that has published 30 qualifying episodes, once the planner answers with plans."""
    w = PlannerClient(session, TASK, worker_id="w0", timeout_s=1.0)
    rng = np.random.default_rng(seed)
    for _ in range(30):
        w.publish_episode(traj(rng), np.ones(3), True)
    assert wait_for(lambda: task_stats(svc).get("ready"), 60)
    return w, rng


def test_the_trainer_process_trains_serves_and_accounts_for_every_update(port, client_session_factory):
    with PlannerService(process_config(port)) as svc:
        w, _ = _ready_worker(svc, client_session_factory(port), seed=0)
        plan = w.plan(np.zeros(3), np.ones(3))
        assert plan is not None and plan.subgoals.shape == (4, 3) and np.isfinite(plan.subgoals).all()
        wait_trained(svc)
        st = w.status()["tasks"][TASK]
        tr = st["training"]
        assert tr["trainer"]["where"] == "process" and tr["trainer"]["restarts"] == 0 and tr["trainer"]["up"]
        assert tr["trainer"]["pid"] not in (None, os.getpid())
        # 30 qualified episodes x 2 updates, all made in the child and reported: none dropped, none pending.
        assert (tr["updates_owed"], tr["updates_done"], tr["updates_dropped"], tr["updates_pending"]) == (60, 60, 0, 0)
        assert st["train_steps"] == 60 and st["model_version"] == 60 and tr["weights_behind_steps"] == 0
        assert st["last_loss"] is not None and np.isfinite(st["last_loss"])
        w.close()


def test_one_trainer_process_trains_every_task_by_its_own_settings(port, client_session_factory):
    maze = "PointMazeU-v3"
    # These maze episodes move 0.3-0.7: they qualify at Fetch's radius, not at the maze's own 0.45 (the known-env
    # table's), so the test gives the maze that radius.
    with PlannerService(
        process_config(port, task_settings=[f"{maze}:k=2,updates_per_episode=3,distance_threshold=0.05"])
    ) as svc:
        session = client_session_factory(port)
        fetch_w = PlannerClient(session, TASK, worker_id="fetch", timeout_s=1.0)
        maze_w = PlannerClient(session, maze, worker_id="maze", timeout_s=1.0)
        rng = np.random.default_rng(2)
        for _ in range(12):
            fetch_w.publish_episode(traj(rng), np.ones(3), True)
            maze_w.publish_episode(traj(rng, d=2), np.ones(2), True)
        wait_trained(svc)
        wait_trained(svc, maze)
        fetch, mz = task_stats(svc), task_stats(svc, maze)
        assert (fetch["train_steps"], mz["train_steps"]) == (24, 36)  # 12 episodes x 2 and x 3 updates
        assert fetch["training"]["trainer"]["pid"] == mz["training"]["trainer"]["pid"] == svc.trainer.pid
        assert fetch_w.plan(np.zeros(3), np.ones(3)).subgoals.shape == (4, 3)
        assert maze_w.plan(np.zeros(2), np.ones(2)).subgoals.shape == (2, 2)
        fetch_w.close()
        maze_w.close()


def _untrained_checkpoint(root, episodes: int = 30) -> None:
    """A task checkpoint with `episodes` qualified rows and their updates owed, none made yet."""
    p = TaskPlanner(
        PlannerSettings(goal_dim=3, k=4, warmup_episodes=10, updates_per_episode=2, batch_size=32, min_train_steps=1)
    )
    rng = np.random.default_rng(3)
    for _ in range(episodes):
        assert p.ingest(traj(rng))
    ckpt.save(
        root,
        TASK,
        {
            "planner": p.state_dict(),
            "tracker": SeqTracker().state(),
            "received": episodes,
            "duplicates": 0,
            "rejected": {},
            "task": TASK,
        },
    )


def test_the_trainer_process_makes_the_same_updates_as_a_training_thread(port, client_session_factory, tmp_path):
    """From the same checkpoint (a buffer and 60 updates owed, no episode arriving), the child makes the updates
    the training thread makes: the same plans, to the last bit, and the same checkpointed weights and Adam state."""
    results = {}
    for where in ("thread", "process"):
        root = tmp_path / where
        _untrained_checkpoint(root)
        with PlannerService(
            service_config(port, checkpoint_dir=str(root), trainer=where, trainer_priority="normal")
        ) as svc:
            wait_trained(svc)
            assert task_stats(svc)["train_steps"] == 60
            ctl = PlannerClient(client_session_factory(port), TASK, timeout_s=1.0)
            plans = []
            assert wait_for(
                lambda ctl=ctl, plans=plans: plans.append(ctl.plan(np.zeros(3), np.ones(3))) or plans[-1] is not None
            )
            results[where] = plans[-1].subgoals
        saved = ckpt.load(root / TASK / ckpt.FILE_NAME)["planner"]
        results[where + "/ckpt"] = saved
    np.testing.assert_array_equal(results["thread"], results["process"])
    a, b = results["thread/ckpt"], results["process/ckpt"]
    assert a["train_steps"] == b["train_steps"] == 60
    for name in a["model"]:
        assert torch.equal(a["model"][name], b["model"][name]), name
    assert b["optim"]["state"][0]["step"] == 60  # the child's optimiser, not this side's untouched one
    for i, sa in a["optim"]["state"].items():
        for key in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(sa[key], b["optim"]["state"][i][key]), (i, key)


def test_a_killed_trainer_process_is_replaced_and_training_goes_on(port, client_session_factory):
    with PlannerService(process_config(port)) as svc:
        w, rng = _ready_worker(svc, client_session_factory(port), seed=1)
        wait_trained(svc)
        first = svc.trainer.pid
        os.kill(first, signal.SIGKILL)
        # The served weights stay while there is no trainer: queries go on being answered.
        assert w.plan(np.zeros(3), np.ones(3)) is not None
        assert wait_for(lambda: svc.trainer.restarts == 1 and svc.trainer.pid != first, 30)
        for _ in range(20):
            w.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: task_stats(svc).get("episodes_received") == 50, 30)
        wait_trained(svc)
        tr = task_stats(svc)["training"]
        assert (tr["updates_owed"], tr["updates_done"], tr["updates_dropped"]) == (100, 100, 0)
        assert tr["trainer"] == {"where": "process", "pid": svc.trainer.pid, "restarts": 1, "up": True}
        assert w.plan(np.zeros(3), np.ones(3)) is not None
        w.close()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped by its parent) counts as gone.
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


def test_a_sigkilled_planner_leaves_no_trainer_behind(port, client_session_factory, processes):
    cmd = [
        sys.executable,
        "-m",
        "planner_service",
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--warmup-episodes",
        "1",
        "--min-train-steps",
        "1",
        "--updates-per-episode",
        "2",
        "--batch-size",
        "16",
        "--trainer-priority",
        "normal",
    ]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    processes.append(proc)
    w = PlannerClient(client_session_factory(port), TASK, worker_id="w0", timeout_s=1.0)
    w.publish_episode(traj(np.random.default_rng(0)), np.ones(3), True)
    training = {}

    def trained() -> bool:
        training.update(((w.status() or {}).get("tasks", {}).get(TASK) or {}).get("training") or {})
        return training.get("updates_done", 0) >= 2

    assert wait_for(trained, 60)
    pid = training["trainer"]["pid"]
    assert pid != proc.pid and _alive(pid)
    proc.kill()
    proc.wait()
    # Its end of the socket closed with the planner: the trainer exits on its own (it holds no port either).
    assert wait_for(lambda: not _alive(pid), 20)
    w.close()


def test_the_default_trainer_process_runs_at_idle_priority(port):
    """SCHED_IDLE: it gets only CPU time nothing else wants, so queries and ingest never wait for training
    (bench/planner_load.py measures what that buys)."""
    with PlannerService(service_config(port, trainer="process")) as svc:
        assert os.sched_getscheduler(svc.trainer.pid) == os.SCHED_IDLE
    with PlannerService(process_config(port)) as svc:
        assert os.sched_getscheduler(svc.trainer.pid) == os.SCHED_OTHER
