"""The planner's query path (planner_service/queries.py): batches, one reply per query, refusals when a query
waited too long or the queue is full. The batch logic with stand-in queries; the refusal with real Zenoh."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import wait_for
from test_planner_service import TASK, raw_query, service_config, task_stats, traj

from planner_service.planner import PlannerSettings, TaskPlanner
from planner_service.queries import Queries
from planner_service.service import PlannerService
from planner_service.tasks import TaskBook
from protocol import codec, keys
from protocol import messages as m
from protocol.client import PlannerClient

pytestmark = pytest.mark.timeout(120)


class StandInQuery:
    """What Queries uses of a zenoh.Query, recording every reply and the final drop."""

    def __init__(self, payload: bytes | None, key: str = f"hp/{TASK}/subgoals") -> None:
        self.key_expr, self.replies, self.dropped = key, [], 0
        self.payload = None if payload is None else type("P", (), {"to_bytes": lambda _self: payload})()

    def reply(self, key, data):
        self.replies.append(("ok", codec.decode_reply(data)))

    def reply_err(self, data):
        self.replies.append(("err", codec.decode_error(data)))

    def drop(self):
        self.dropped += 1


def _trained_book() -> tuple[TaskBook, TaskPlanner]:
    book = TaskBook()
    ts = book.create(TASK)
    p = ts.planner = TaskPlanner(PlannerSettings(goal_dim=3, warmup_episodes=5, min_train_steps=5, batch_size=16))
    rng = np.random.default_rng(0)
    for _ in range(10):
        p.ingest(traj(rng))
    for _ in range(10):
        p.train_step()
    p.publish()
    assert p.ready
    return book, p


def _request(start, goal, **kw) -> bytes:
    return codec.encode(m.SubgoalRequest(TASK, np.asarray(start, np.float32), np.asarray(goal, np.float32), **kw))


def test_a_batch_answers_every_query_once_and_refuses_the_ones_that_waited_too_long():
    book, p = _trained_book()
    queries = Queries("hp", book, 1 << 20, set, max_wait_ms=40.0)
    rng = np.random.default_rng(1)
    pairs = [(rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)) for _ in range(12)]
    fresh = [StandInQuery(_request(s, g)) for s, g in pairs]
    stale = StandInQuery(_request(*pairs[0]))  # no deadline of its own, waited 100 ms: past the service's 40 ms
    tight = StandInQuery(_request(*pairs[0], deadline_ms=10.0))  # waited 6 ms, over half its 10 ms deadline
    loose = StandInQuery(_request(*pairs[0], deadline_ms=1000.0))  # waited 100 ms of a 1 s deadline: answered
    junk = StandInQuery(b"\xc1")
    wrong_size = StandInQuery(_request([0.0, 0.0], [1.0, 1.0]))
    now = time.monotonic()
    batch = [(q, now) for q in fresh] + [
        (stale, now - 0.1),
        (tight, now - 0.006),
        (loose, now - 0.1),
        (junk, now),
        (wrong_size, now),
    ]
    queries.answer_batch(batch)
    for q, _ in batch:
        assert len(q.replies) == 1 and q.dropped == 1  # exactly one reply, then the final message
    for q, (s, g) in zip(fresh, pairs):
        kind, rep = q.replies[0]
        assert kind == "ok" and rep.ready
        # one forward pass for the batch gives each query the plan it would get alone
        np.testing.assert_allclose(rep.subgoals, p.plan(s, g)[0], rtol=1e-5, atol=1e-6)
    assert [q.replies[0][1].code for q in (stale, tight)] == [m.OVERLOADED, m.OVERLOADED]
    assert "waited 100 ms" in stale.replies[0][1].message
    assert loose.replies[0][0] == "ok"
    assert junk.replies[0][1].code == m.NOT_MSGPACK and wrong_size.replies[0][1].code == m.GOAL_SIZE_MISMATCH
    ts = book.tasks[TASK]
    assert ts.queries["ok"] == 13 and ts.queries["error:overloaded"] == 2
    assert queries.counters == {"batches": 1, "batched": 17}


def test_a_full_queue_refuses_at_once_with_overloaded(port, client_session_factory):
    with PlannerService(service_config(port, max_pending_queries=0)) as svc:
        s = client_session_factory(port)
        w = PlannerClient(s, TASK, worker_id="w0", timeout_s=1.0)
        w.publish_episode(traj(np.random.default_rng(0)), np.ones(3), True)
        assert wait_for(lambda: task_stats(svc).get("episodes_received") == 1)
        replies = raw_query(s, keys.subgoals_key("hp", TASK), _request(np.zeros(3), np.ones(3)))
        assert [(kind, codec.decode_error(body).code) for kind, body in replies] == [("err", m.OVERLOADED)]
        assert w.plan(np.zeros(3), np.ones(3)) is None and w.counters["error.overloaded"] == 1
        assert task_stats(svc)["queries"]["error:overloaded"] == 2
        w.close()


def test_many_queries_at_once_are_answered_once_each_in_fewer_passes(port, client_session_factory):
    with PlannerService(service_config(port)) as svc:
        s = client_session_factory(port)
        w = PlannerClient(s, TASK, worker_id="w0", timeout_s=5.0)
        rng = np.random.default_rng(0)
        for _ in range(30):
            w.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: task_stats(svc).get("ready"), 30)
        before = dict(svc.queries.counters)
        plans = w.plan_many(rng.uniform(-1, 1, (200, 3)), rng.uniform(-1, 1, (200, 3)))  # 200 gets in flight
        assert all(p is not None for p in plans) and w.counters["ok"] == 200
        assert w.counters["timeout"] == w.counters["no_reply"] == w.counters["error"] == 0
        done = svc.queries.counters["batched"] - before["batched"]
        passes = svc.queries.counters["batches"] - before["batches"]
        assert done == 200 and passes < done  # at least one pass answered several queries
        w.close()
