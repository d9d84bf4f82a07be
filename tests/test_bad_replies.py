"""Subgoal replies that are no answer to their request: in plain mode any local process can declare a queryable on
a task's subgoal key. Each bad reply (garbage bytes, subgoals of another size or k, NaN, values far outside the
task's goals) is counted as `error.bad_reply`; the episode acts on its own goal and the worker trains on."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections import Counter

import numpy as np
import pytest
import zenoh

from agent_worker.planner_link import PlannerLink
from protocol import codec, keys
from protocol import messages as m
from protocol.client import PlannerClient
from protocol.zenoh_config import ZenohSettings, make_zenoh_config
from tests.conftest import free_port

TASK = "FetchReach-v4"
GOAL_DIM = 3


def reply(subgoals, k: int | None = None) -> bytes:
    sg = np.asarray(subgoals, np.float32)
    return codec.encode(
        m.SubgoalReply(ready=True, subgoals=sg, model_version=1, train_steps=1, k=k if k is not None else len(sg))
    )


def line(start: np.ndarray, goal: np.ndarray, k: int = 4) -> np.ndarray:
    return np.linspace(start, goal, k + 2)[1:-1]


# name -> the reply's bytes for a request of (start, goal). The good one is the line from start to goal.
REPLIES = {
    "garbage": lambda s, g: b"\xc1 not msgpack \x00\xff",
    "other_goal_size": lambda s, g: reply(np.zeros((4, GOAL_DIM + 2))),
    "size_not_divisible": lambda s, g: reply(np.zeros((1, 10)), k=4),  # 10 numbers: no k x 3
    "k_not_as_stated": lambda s, g: reply(line(s, g, 3), k=4),
    "nan": lambda s, g: reply(np.full((4, GOAL_DIM), np.nan)),
    "huge": lambda s, g: reply(np.full((4, GOAL_DIM), 1e30)),
    "good": lambda s, g: reply(line(s, g)),
}
BAD = [name for name in REPLIES if name != "good"]


class RogueQueryable:
    """A Zenoh router in this process answering subgoal queries in turn with each kind of REPLIES."""

    def __init__(self, port: int, kinds: list[str]) -> None:
        self.session = zenoh.open(make_zenoh_config(ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"])))
        self.kinds = kinds  # tests may swap it
        self.sent: Counter = Counter()
        self.answered = 0
        self.lock = threading.Lock()
        self.queryable = self.session.declare_queryable(keys.subgoals_key("hp", TASK), self.answer)

    def answer(self, query: zenoh.Query) -> None:
        req = codec.decode_subgoal_request(query.payload.to_bytes())
        with self.lock:
            kind = self.kinds[self.answered % len(self.kinds)]
            self.answered += 1
            self.sent[kind] += 1
        query.reply(query.key_expr, REPLIES[kind](req.start, req.goal))

    def close(self) -> None:
        self.queryable.undeclare()
        self.session.close()


@pytest.fixture
def rogue_port():
    return free_port()


def test_each_kind_of_bad_reply_is_counted_and_gives_no_plan(rogue_port, client_session_factory):
    rogue = RogueQueryable(rogue_port, ["good"])
    try:
        link = PlannerLink(PlannerClient(client_session_factory(rogue_port), TASK, timeout_s=2.0), None, 2.0)
        start, goal = np.zeros((1, GOAL_DIM), np.float32), np.ones((1, GOAL_DIM), np.float32)
        for n, kind in enumerate(BAD, start=1):
            rogue.kinds = [kind]
            assert link.plan_many(start, goal) == [None], kind
            assert link.counters["error.bad_reply"] == n, (kind, link.counters)
            assert link.client.last_error.code == "bad_reply"
        rogue.kinds = ["good"]
        [plan] = link.plan_many(start, goal)
        assert plan is not None and plan.subgoals.shape == (4, GOAL_DIM)
        assert link.counters["ok"] == 1 and link.counters["error"] == len(BAD)
    finally:
        rogue.close()


def test_once_the_worker_knows_its_goals_far_away_subgoals_are_refused(rogue_port, client_session_factory):
    """Before it has seen any episode only values beyond 1e6 are refused; after 20 episodes its own box."""
    rogue = RogueQueryable(rogue_port, ["good"])
    try:
        link = PlannerLink(PlannerClient(client_session_factory(rogue_port), TASK, timeout_s=2.0), None, 2.0)
        start, far = np.zeros((1, GOAL_DIM), np.float32), np.full((1, GOAL_DIM), 1e3, np.float32)
        assert link.plan_many(start, far)[0] is not None  # nothing known yet: 1e3 may be this task's scale
        rng = np.random.default_rng(0)
        for _ in range(20):  # the worker's episodes: goals within the unit cube
            ag = rng.uniform(0, 1, (6, GOAL_DIM)).astype(np.float32)
            link.publish_episode(ag, ag[-1], False)
        assert link.plan_many(start, far) == [None]
        assert link.counters["error.bad_reply"] == 1
        assert link.plan_many(start, np.full((1, GOAL_DIM), 0.5, np.float32))[0] is not None
    finally:
        rogue.close()


@pytest.mark.timeout(300)
def test_a_worker_trains_through_a_rogue_queryable_and_counts_its_replies(rogue_port, tmp_path, processes):
    rogue = RogueQueryable(rogue_port, [*BAD, "good"])
    try:
        run_dir = tmp_path / "worker"
        cmd = [
            sys.executable,
            "-m",
            "agent_worker",
            "--env",
            TASK,
            "--planner",
            "on",
            "--connect",
            f"tcp/127.0.0.1:{rogue_port}",
            "--epochs",
            "2",
            "--cycles",
            "4",
            "--rollouts",
            "2",
            "--updates",
            "2",
            "--batch-size",
            "16",
            "--hidden",
            "16",
            "--test-episodes",
            "2",
            "--plan-timeout-s",
            "2.0",
            "--run-dir",
            str(run_dir),
            "--no-progress",
            "--no-tensorboard",
            "--worker-id",
            "w0",
        ]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        processes.append(proc)
        out, _ = proc.communicate(timeout=280)
        assert proc.returncode == 0, out[-3000:]
    finally:
        rogue.close()
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [0, 1]
    counters = rows[-1]["planner_queries"]
    bad_sent = sum(rogue.sent[k] for k in BAD)
    assert all(rogue.sent[k] >= 2 for k in REPLIES), rogue.sent  # every kind was served, more than once
    # Every bad reply counted as one, every good one used as a plan (less any that came after the worker's 2 s
    # deadline on a loaded machine: those are the worker's timeouts; on an idle one there are none).
    late = counters["timeout"] + counters["no_reply"]
    assert bad_sent - late <= counters["error.bad_reply"] <= bad_sent, (counters, rogue.sent)
    assert rogue.sent["good"] - late <= counters["ok"] <= rogue.sent["good"], (counters, rogue.sent)
    assert any(r["plan_share"] > 0 for r in rows), rows
    assert "bad subgoal reply" in (run_dir / "worker.log").read_text()
