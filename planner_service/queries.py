"""Queries: subgoals for (start, goal) from a task's inference snapshot, and the service's status.

Subgoal queries are batched: the Zenoh callback only checks the key and puts the query in a bounded queue
(full: refused at once, `overloaded`); the query thread takes every query waiting, refuses those that waited
so long that an answer would reach the caller after its deadline (`overloaded`), and answers the rest of each
task with one forward pass. A query gets exactly one reply, ok or error. Under load the batches grow, and a
pass of 16 rows costs about what 2 single ones do, so the planner sheds late queries cheaply and answers the
others in fewer passes. (Answering in the callbacks instead, and batching there whenever a callback found
another at work, measured far worse: a callback that answers a batch holds up Zenoh's receiving thread.)
A bad request gets `reply_err` with a stable code, counted under its task (or as invalid when the task cannot
be read). Status queries are answered in their callback."""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from hp_common.memory import rss_mib
from planner_service.tasks import TaskBook
from protocol import codec, keys
from protocol import messages as m

log = logging.getLogger("hp.planner")

MAX_BATCH = 256  # queries answered in one pass of the query thread


class Queries:
    def __init__(
        self,
        prefix: str,
        book: TaskBook,
        max_payload_bytes: int,
        live_workers: Callable[[], set[tuple[str, str]]],
        stop: threading.Event | None = None,
        max_pending: int = 2048,
        max_wait_ms: float = 25.0,
    ) -> None:
        self.prefix = prefix
        self.book = book
        self.max_payload_bytes = max_payload_bytes
        self.live_workers = live_workers
        self.started = time.monotonic()
        self.max_pending = max_pending
        self.max_wait_s = max_wait_ms / 1e3
        self._pending: collections.deque[tuple[zenoh.Query, float]] = collections.deque()
        self.stop = stop or threading.Event()
        self._wake = threading.Event()
        # batches: passes of the query thread; batched: the queries in them (batched / batches = mean size)
        self.counters = {"batches": 0, "batched": 0}
        self.memory = {"heap_trims": 0}  # malloc_trims done (run() does them)

    # ---- subgoals -------------------------------------------------------------------------------
    def on_subgoal_query(self, query: zenoh.Query) -> None:
        """The Zenoh callback: as little as possible under the interpreter's lock."""
        try:
            if not keys.is_concrete(str(query.key_expr)):
                # One error reply, from here: the status queryable stays silent on such a query.
                self._error(query, m.BAD_KEY, "a subgoal query names one task: {prefix}/{task}/subgoals, no wildcard")
                return
            if len(self._pending) >= self.max_pending:
                self._error(query, m.OVERLOADED, f"{len(self._pending)} queries are waiting already; ask again later")
                return
            self._pending.append((query, time.monotonic()))
            self._wake.set()
        except Exception as e:
            log.exception("subgoal query failed")
            self._error(query, m.INTERNAL, str(e))

    def wake(self) -> None:
        self._wake.set()

    def run(self) -> None:
        """The query thread, until `stop` is set (then it answers what is still waiting)."""
        while True:
            self._wake.wait(0.5)
            self._wake.clear()
            while self._pending:
                batch = []
                while self._pending and len(batch) < MAX_BATCH:
                    batch.append(self._pending.popleft())
                try:
                    self.answer_batch(batch)
                except Exception:  # a bug: logged; never lose the thread
                    log.exception("query batch failed")
            if self.stop.is_set():
                return

    def answer_batch(self, batch: list[tuple[zenoh.Query, float]]) -> None:
        now = time.monotonic()
        by_task: dict[str, list[tuple[zenoh.Query, m.SubgoalRequest]]] = {}
        for query, arrived in batch:
            try:
                req = self._request(query)
                waited = now - arrived
                # Half the caller's deadline: the other half is for what the planner cannot see (the way here, the
                # wait for its callback, the way back).
                limit = self.max_wait_s if req.deadline_ms is None else 0.5e-3 * req.deadline_ms
                if waited > limit:
                    raise m.ProtocolError(
                        m.OVERLOADED,
                        f"the query waited {waited * 1e3:.0f} ms in the planner's queue "
                        f"(limit {limit * 1e3:.0f} ms); ask again later",
                    )
                self._check(req)
                by_task.setdefault(req.task, []).append((query, req))
            except m.ProtocolError as e:
                self._error(query, e.code, e.message)
            except Exception as e:
                log.exception("subgoal query failed")
                self._error(query, m.INTERNAL, str(e))
        for task, items in by_task.items():
            try:
                replies = self._answer_task(task, [req for _, req in items])
            except Exception as e:
                log.exception("subgoal queries of %s failed", task)
                replies = [e] * len(items)
            for (query, _), reply in zip(items, replies):
                if isinstance(reply, Exception):
                    self._error(query, m.INTERNAL, str(reply))
                else:
                    self._reply(query, reply)
        self.counters["batches"] += 1
        self.counters["batched"] += len(batch)

    def _request(self, query: zenoh.Query) -> m.SubgoalRequest:
        payload = query.payload
        if payload is None:
            raise m.ProtocolError(m.BAD_FIELD, "a subgoal query needs a payload (SubgoalRequest)")
        task = keys.parse_task(self.prefix, str(query.key_expr))
        req = codec.decode_subgoal_request(payload.to_bytes(), max_payload_bytes=self.max_payload_bytes)
        if task is not None and req.task != task:
            raise m.ProtocolError(m.BAD_FIELD, f"request task {req.task!r} does not match key task {task!r}")
        return req

    def _check(self, req: m.SubgoalRequest) -> None:
        ts = self.book.tasks.get(req.task)
        if ts is None or ts.planner is None:
            raise m.ProtocolError(m.UNKNOWN_TASK, f"no episodes of task {req.task!r} have been received")
        p = ts.planner
        if req.start.shape[0] != p.s.goal_dim:
            raise m.ProtocolError(
                m.GOAL_SIZE_MISMATCH,
                f"task {req.task!r} has goal size {p.s.goal_dim}, request has {req.start.shape[0]}",
            )
        if req.k is not None and req.k != p.s.k:
            raise m.ProtocolError(m.BAD_K, f"this planner is trained for k={p.s.k}, request asked k={req.k}")

    def _answer_task(self, task: str, reqs: list[m.SubgoalRequest]) -> list[bytes]:
        ts = self.book.tasks[task]
        p = ts.planner
        out = p.plan_many(np.stack([r.start for r in reqs]), np.stack([r.goal for r in reqs]))
        if out is None:
            ts.queries["not_ready"] += len(reqs)
            return [
                codec.encode(
                    m.SubgoalReply(
                        ready=False,
                        subgoals=np.zeros((0, p.s.goal_dim), np.float32),
                        model_version=p.model_version,
                        train_steps=p.train_steps,
                        k=p.s.k,
                    )
                )
            ] * len(reqs)
        subgoals, version = out
        ts.queries["ok"] += len(reqs)
        return [
            codec.encode(
                m.SubgoalReply(ready=True, subgoals=sg, model_version=version, train_steps=p.train_steps, k=p.s.k)
            )
            for sg in subgoals
        ]

    def answer(self, req: m.SubgoalRequest) -> bytes:
        """One request's reply bytes (raises ProtocolError): what the query thread answers, for one query."""
        self._check(req)
        return self._answer_task(req.task, [req])[0]

    def _reply(self, query: zenoh.Query, data: bytes) -> None:
        try:
            query.reply(query.key_expr, data)
        except Exception as e:
            log.warning("could not send a subgoal reply: %s", e)
        finally:
            query.drop()  # the final message now: the caller stops waiting at once

    # ---- status ---------------------------------------------------------------------------------
    def status(self) -> m.StatusReply:
        workers = sorted(f"{t}/{w}" for t, w in self.live_workers())
        tasks = {t: ts.stats() for t, ts in list(self.book.tasks.items())}
        rss = rss_mib()
        return m.StatusReply(
            tasks=tasks,
            workers=workers,
            uptime_s=round(time.monotonic() - self.started, 3),
            invalid=dict(self.book.invalid),
            memory={"rss_mib": None if rss is None else round(rss, 1), **self.memory},
        )

    def on_status_query(self, query: zenoh.Query) -> None:
        try:
            key = str(query.key_expr)
            if not keys.is_concrete(key):
                # A wildcard query gets one reply in all: the subgoal queryable's error when it reaches that
                # one too, else this one's.
                if not zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(keys.all_subgoals_key(self.prefix))):
                    self._error(query, m.BAD_KEY, "the status query is on {prefix}/status, no wildcard")
                return
            query.reply(query.key_expr, codec.encode(self.status()))
        except Exception as e:
            log.exception("status query failed")
            self._error(query, m.INTERNAL, str(e))

    def status_line(self) -> str:
        parts = []
        for t, ts in list(self.book.tasks.items()):
            st = ts.stats()
            loss = st["last_loss"] if st["last_loss"] is None else round(st["last_loss"], 3)
            groups = "".join(f" group {gid} {len(g['members'])}/{g['size']}" for gid, g in st["groups"].items())
            tr = st["training"]
            # Training that falls behind says so: the updates per episode it made, and what the cap dropped.
            behind = (
                ""
                if not tr or not tr["updates_dropped"]
                else (
                    f" behind: {tr['updates_per_episode_made']:.1f}/{tr['updates_per_episode']} updates per episode, "
                    f"{tr['updates_dropped']} dropped"
                )
            )
            parts.append(
                f"{t}: eps {st['episodes_received']} qual {st['qualified']} buf {st['buffer_fill']} "
                f"steps {st['train_steps']} loss {loss} ready {st['ready']} rej {st['rejected_total']} "
                f"dup {st['duplicates']} miss {st['missing']} replayed {st['replayed']}{behind}{groups}"
            )
        return f"status: workers {len(self.live_workers())}; " + ("; ".join(parts) if parts else "no tasks yet")

    def _error(self, query: zenoh.Query, code: str, message: str) -> None:
        task = keys.parse_task(self.prefix, str(query.key_expr))
        if task is not None and task in self.book.tasks:
            self.book.tasks[task].queries["error:" + code] += 1
        else:
            self.book.invalid["query:" + code] += 1
        try:
            query.reply_err(codec.error_bytes(code, message))
        except Exception as e:
            log.warning("could not send error reply: %s", e)
        finally:
            query.drop()
