"""Queries: subgoals for (start, goal) from a task's inference snapshot, and the service's status.
Answered in Zenoh's callback thread; a bad request gets `reply_err` with a stable code, and is
counted under its task (or as invalid when the task cannot be read)."""
from __future__ import annotations

import logging
import time
from typing import Callable

import numpy as np
import zenoh

from planner_service.tasks import TaskBook
from protocol import codec, keys
from protocol import messages as m

log = logging.getLogger("hp.planner")


class Queries:
    def __init__(self, prefix: str, book: TaskBook, max_payload_bytes: int,
                 live_workers: Callable[[], set[tuple[str, str]]]) -> None:
        self.prefix = prefix
        self.book = book
        self.max_payload_bytes = max_payload_bytes
        self.live_workers = live_workers
        self.started = time.monotonic()

    # ---- subgoals -------------------------------------------------------------------------------
    def on_subgoal_query(self, query: zenoh.Query) -> None:
        try:
            if not keys.is_concrete(str(query.key_expr)):
                # One error reply, from here: the status queryable stays silent on such a query.
                raise m.ProtocolError(m.BAD_KEY, "a subgoal query names one task: {prefix}/{task}/subgoals, no wildcard")
            payload = query.payload
            if payload is None:
                raise m.ProtocolError(m.BAD_FIELD, "a subgoal query needs a payload (SubgoalRequest)")
            task = keys.parse_task(self.prefix, str(query.key_expr))
            req = codec.decode_subgoal_request(payload.to_bytes(), max_payload_bytes=self.max_payload_bytes)
            if task is not None and req.task != task:
                raise m.ProtocolError(m.BAD_FIELD, f"request task {req.task!r} does not match key task {task!r}")
            query.reply(query.key_expr, self.answer(req))
        except m.ProtocolError as e:
            self._error(query, e.code, e.message)
        except Exception as e:
            log.exception("subgoal query failed")
            self._error(query, m.INTERNAL, str(e))

    def answer(self, req: m.SubgoalRequest) -> bytes:
        ts = self.book.tasks.get(req.task)
        if ts is None or ts.planner is None:
            raise m.ProtocolError(m.UNKNOWN_TASK, f"no episodes of task {req.task!r} have been received")
        p = ts.planner
        if req.start.shape[0] != p.s.goal_dim:
            raise m.ProtocolError(m.GOAL_SIZE_MISMATCH, f"task {req.task!r} has goal size {p.s.goal_dim}, "
                                                        f"request has {req.start.shape[0]}")
        if req.k is not None and req.k != p.s.k:
            raise m.ProtocolError(m.BAD_K, f"this planner is trained for k={p.s.k}, request asked k={req.k}")
        out = p.plan(req.start, req.goal)
        if out is None:
            ts.queries["not_ready"] += 1
            return codec.encode(m.SubgoalReply(ready=False, subgoals=np.zeros((0, p.s.goal_dim), np.float32),
                                               model_version=p.model_version, train_steps=p.train_steps, k=p.s.k))
        sg, version = out
        ts.queries["ok"] += 1
        return codec.encode(m.SubgoalReply(ready=True, subgoals=sg, model_version=version,
                                           train_steps=p.train_steps, k=p.s.k))

    # ---- status ---------------------------------------------------------------------------------
    def status(self) -> m.StatusReply:
        workers = sorted(f"{t}/{w}" for t, w in self.live_workers())
        tasks = {t: ts.stats() for t, ts in list(self.book.tasks.items())}
        return m.StatusReply(tasks=tasks, workers=workers, uptime_s=round(time.monotonic() - self.started, 3),
                             invalid=dict(self.book.invalid))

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
            behind = "" if not tr or not tr["updates_dropped"] else (
                f" behind: {tr['updates_per_episode_made']:.1f}/{tr['updates_per_episode']} updates per episode, "
                f"{tr['updates_dropped']} dropped")
            parts.append(f"{t}: eps {st['episodes_received']} qual {st['qualified']} buf {st['buffer_fill']} "
                         f"steps {st['train_steps']} loss {loss} ready {st['ready']} rej {st['rejected_total']} "
                         f"dup {st['duplicates']} miss {st['missing']}{behind}{groups}")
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
