"""The Zenoh edge of the planner: episode subscriber, subgoal and status queryables, worker presence,
replay repair. decode -> planner -> reply / reply_err. ``run(config, stop_event)`` runs until stopped.

Threads: Zenoh callbacks only decode, validate and enqueue episodes (or answer one query from the
planner's inference snapshot); one ingest thread owns dedup + buffers; one training thread spends the
update budget; one repair thread asks live workers to replay episodes the service has not seen.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import Counter
from typing import Any

import numpy as np
import torch
import zenoh

from planner_service import checkpoint as ckpt
from planner_service.config import PlannerServiceConfig
from planner_service.planner import PlannerSettings, TaskPlanner
from planner_service.seqtrack import SeqTracker
from protocol import codec, keys
from protocol import messages as m
from protocol.zenoh_config import make_zenoh_config

log = logging.getLogger("hp.planner")
OVERLOADED = m.OVERLOADED


class TaskState:
    """Everything the service keeps for one task."""

    def __init__(self, task: str):
        self.task = task
        self.planner: TaskPlanner | None = None
        self.tracker = SeqTracker()
        self.rejected: Counter = Counter()
        self.duplicates = 0
        self.received = 0
        self.queries = Counter()
        self.last_ckpt_step = 0

    def stats(self) -> dict[str, Any]:
        p = self.planner
        loss = p.last_loss if p is not None else float("nan")
        return {
            "episodes_received": self.received,
            "rejected": dict(self.rejected),
            "rejected_total": sum(self.rejected.values()),
            "duplicates": self.duplicates,
            "missing": self.tracker.missing(),
            "qualified": p.qualified if p else 0,
            "buffer_fill": p.filled if p else 0,
            "train_steps": p.train_steps if p else 0,
            "pending_updates": p.budget if p else 0,
            "last_loss": None if not math.isfinite(loss) else loss,
            "model_version": p.model_version if p else 0,
            "ready": bool(p.ready) if p else False,
            "goal_dim": p.s.goal_dim if p else None,
            "k": p.s.k if p else None,
            "queries": dict(self.queries),
        }


class PlannerService:
    def __init__(self, config: PlannerServiceConfig):
        self.cfg = config
        self.prefix = keys.check_prefix(config.prefix)
        self.tasks: dict[str, TaskState] = {}
        self.tasks_lock = threading.Lock()
        self.ingest_lock = threading.Lock()  # held while an episode is applied, and while snapshotting
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.invalid: Counter = Counter()
        self.live: set[tuple[str, str]] = set()
        self.live_lock = threading.Lock()
        self.train_wake = threading.Event()
        self.repair_wake = threading.Event()
        self.repair_due: set[tuple[str, str]] = set()
        self._repair_tries: dict[tuple[str, str, str], tuple[int, int]] = {}
        self.last_heard: dict[tuple[str, str], float] = {}  # (task, worker_id) -> monotonic time of its last episode
        self.started = time.monotonic()
        self.stop = threading.Event()
        self.session: zenoh.Session | None = None
        self._decl: list = []
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------ tasks
    def task_state(self, task: str) -> TaskState:
        st = self.tasks.get(task)
        if st is None:
            with self.tasks_lock:
                st = self.tasks.get(task)
                if st is None:
                    st = self.tasks[task] = TaskState(task)
        return st

    def _settings(self, goal_dim: int) -> PlannerSettings:
        return PlannerSettings.for_task(self.cfg.planner, goal_dim)

    def restore(self) -> None:
        root = self.cfg.checkpoint_dir
        if not root:
            return
        for task in ckpt.list_tasks(root):
            try:
                keys.check_chunk(task, "task")
                state = ckpt.load(ckpt.task_dir(root, task) / ckpt.FILE_NAME)
                ts = self.task_state(task)
                p = TaskPlanner(self._settings(int(state["planner"]["settings_goal_dim"])))
                p.load_state_dict(state["planner"])
                ts.planner = p
                ts.tracker.load(state["tracker"])
                ts.received = int(state["received"])
                ts.duplicates = int(state["duplicates"])
                ts.rejected = Counter({k: int(v) for k, v in state["rejected"].items()})
                ts.last_ckpt_step = p.train_steps
                log.info("restored %s: buffer %d, train steps %d, qualified %d", task, p.filled, p.train_steps,
                         p.qualified)
            except Exception as e:  # a bad checkpoint must not stop the service
                log.error("could not restore checkpoint of task %s: %s", task, e)

    def save_checkpoint(self, ts: TaskState) -> None:
        if not self.cfg.checkpoint_dir or ts.planner is None:
            return
        with self.ingest_lock:
            state = {"planner": ts.planner.state_dict(), "tracker": ts.tracker.state(), "received": ts.received,
                     "duplicates": ts.duplicates, "rejected": dict(ts.rejected), "task": ts.task}
        path = ckpt.save(self.cfg.checkpoint_dir, ts.task, state)
        ts.last_ckpt_step = state["planner"]["train_steps"]
        if self.cfg.keep_snapshots:
            ckpt.keep_snapshot(path, ts.last_ckpt_step)
        log.info("checkpoint %s at train step %d", ts.task, ts.last_ckpt_step)

    # ------------------------------------------------------------ episodes (callback: decode, validate, enqueue)
    def on_episode(self, sample: zenoh.Sample) -> None:
        try:
            key = str(sample.key_expr)
            task = keys.parse_task(self.prefix, key)
            payload = sample.payload.to_bytes()
            self.submit_episode(task, payload)
        except Exception as e:  # never let a callback raise
            log.exception("episode callback failed: %s", e)

    def submit_episode(self, task: str | None, payload: bytes) -> None:
        try:
            msg = codec.decode_episode(payload, max_payload_bytes=self.cfg.max_payload_bytes)
            if task is not None and msg.task != task:
                raise m.ProtocolError(m.BAD_FIELD, f"episode task {msg.task!r} does not match key task {task!r}")
        except m.ProtocolError as e:
            self._reject(task, e.code, e.message)
            return
        self.last_heard[(msg.task, msg.worker_id)] = time.monotonic()
        if self.queue.qsize() >= self.cfg.max_queue:
            self._reject(msg.task, OVERLOADED, "ingest queue full")
            return
        self.queue.put(msg)

    def _reject(self, task: str | None, code: str, message: str) -> None:
        ok_task = False
        if task is not None:
            try:
                keys.check_chunk(task)
                ok_task = True
            except ValueError:
                pass
        if ok_task:
            self.task_state(task).rejected[code] += 1
        else:
            self.invalid[code] += 1
        log.warning("rejected episode (task %s): %s: %s", task, code, message)

    def apply_episode(self, msg: m.EpisodeMsg) -> None:
        ts = self.task_state(msg.task)
        d = msg.achieved_goals.shape[1]
        with self.ingest_lock:
            # The seq is resolved even if the episode is then rejected, so a rejected episode is not a gap.
            if not ts.tracker.observe(msg.worker_id, msg.stream, msg.seq):
                ts.duplicates += 1
                return
            st = ts.tracker.streams.get((msg.worker_id, msg.stream))
            had_holes = st is not None and st.holes() > 0
            if ts.planner is not None and ts.planner.s.goal_dim != d:
                ts.rejected[m.GOAL_SIZE_MISMATCH] += 1
                log.warning("rejected episode of %s from %s: goal size %d, task has %d", msg.task, msg.worker_id, d,
                            ts.planner.s.goal_dim)
                return
            if ts.planner is None:
                ts.planner = TaskPlanner(self._settings(d))
                log.info("new task %s: goal size %d, k %d", msg.task, d, self.cfg.planner.k)
            ts.received += 1
            q = ts.planner.ingest(msg.achieved_goals)
        if q:
            self.train_wake.set()
        if had_holes:
            self.repair_due.add((msg.task, msg.worker_id))
            self.repair_wake.set()

    # ------------------------------------------------------------ training
    def _train_loop(self) -> None:
        chunk = 10
        while not self.stop.is_set():
            worked = False
            for ts in list(self.tasks.values()):
                p = ts.planner
                if p is None:
                    continue
                n = p.available_budget(chunk)
                for _ in range(n):
                    p.train_step()
                    p.spend_budget(1)
                worked = worked or n > 0
                if n == 0 and p.filled and p.model_version != p.train_steps:
                    p.publish()  # idle: let the inference copy catch up with the latest weights
                if n and p.train_steps - ts.last_ckpt_step >= self.cfg.checkpoint_every:
                    try:
                        self.save_checkpoint(ts)
                    except Exception as e:
                        log.error("checkpoint of %s failed: %s", ts.task, e)
            if not worked:
                self.train_wake.wait(0.5)
                self.train_wake.clear()

    # ------------------------------------------------------------ queries
    def on_subgoal_query(self, query: zenoh.Query) -> None:
        try:
            payload = query.payload
            if payload is None:
                raise m.ProtocolError(m.BAD_FIELD, "a subgoal query needs a payload (SubgoalRequest)")
            task = keys.parse_task(self.prefix, str(query.key_expr))
            req = codec.decode_subgoal_request(payload.to_bytes(), max_payload_bytes=self.cfg.max_payload_bytes)
            if task is not None and req.task != task:
                raise m.ProtocolError(m.BAD_FIELD, f"request task {req.task!r} does not match key task {task!r}")
            query.reply(query.key_expr, self.answer(req))
        except m.ProtocolError as e:
            self._query_error(query, e.code, e.message)
        except Exception as e:
            log.exception("subgoal query failed")
            self._query_error(query, m.INTERNAL, str(e))

    def answer(self, req: m.SubgoalRequest) -> bytes:
        ts = self.tasks.get(req.task)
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

    def _query_error(self, query, code: str, message: str) -> None:
        task = keys.parse_task(self.prefix, str(query.key_expr))
        if task is not None and task in self.tasks:
            self.tasks[task].queries["error:" + code] += 1
        else:
            self.invalid["query:" + code] += 1
        try:
            query.reply_err(codec.error_bytes(code, message))
        except Exception as e:
            log.warning("could not send error reply: %s", e)

    def status(self) -> m.StatusReply:
        with self.live_lock:
            workers = sorted(f"{t}/{w}" for t, w in self.live)
        tasks = {t: ts.stats() for t, ts in list(self.tasks.items())}
        return m.StatusReply(tasks=tasks, workers=workers, uptime_s=round(time.monotonic() - self.started, 3),
                             invalid=dict(self.invalid))

    def on_status_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(query.key_expr, codec.encode(self.status()))
        except Exception as e:
            log.exception("status query failed")
            self._query_error(query, m.INTERNAL, str(e))

    # ------------------------------------------------------------ presence and replay repair
    def on_presence(self, sample: zenoh.Sample) -> None:
        try:
            tw = keys.parse_presence(self.prefix, str(sample.key_expr))
            if tw is None:
                return
            with self.live_lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    self.live.add(tw)
                    self.repair_due.add(tw)
                    self.repair_wake.set()
                else:
                    self.live.discard(tw)
        except Exception:
            log.exception("presence callback failed")

    def _repair_loop(self) -> None:
        last_sweep = 0.0
        while not self.stop.is_set():
            self.repair_wake.wait(0.2)
            self.repair_wake.clear()
            if self.stop.is_set():
                return
            due, self.repair_due = self.repair_due, set()
            now = time.monotonic()
            if now - last_sweep >= self.cfg.repair_interval_s:
                last_sweep = now
                with self.live_lock:
                    live = set(self.live)
                # Workers whose episodes are flowing need no sweep: a loss among them shows up as a hole (which
                # triggers a repair) when the next one arrives. Sweep the quiet ones, for losses at the tail.
                due |= {tw for tw in live if now - self.last_heard.get(tw, 0.0) >= self.cfg.repair_interval_s}
            for task, wid in due:
                if self.stop.is_set():
                    return
                try:
                    self.repair(task, wid)
                except Exception as e:
                    log.warning("replay from %s/%s failed: %s", task, wid, e)
            self.stop.wait(0.1)  # at most ~10 repair rounds per second

    def repair(self, task: str, worker_id: str) -> int:
        """Ask one worker to resend what we have not seen; returns how many new episodes it brought."""
        ts = self.task_state(task)
        with self.ingest_lock:
            latest = ts.tracker.latest_stream(worker_id)
            stream, from_seq = (latest[0], latest[1].hi) if latest else ("", 0)
            holes_above = min(latest[1].above) if latest and latest[1].above else None
        if stream:
            # A gap that several replays did not fill (e.g. the episode was invalid, or evicted) is given up.
            key = (task, worker_id, stream)
            last_hi, tries = self._repair_tries.get(key, (-1, 0))
            tries = tries + 1 if last_hi == from_seq and holes_above is not None else 0
            self._repair_tries[key] = (from_seq, tries)
            if tries >= 3:
                self.queue.put(_MarkLost(task, worker_id, stream, holes_above))
                self._repair_tries.pop(key, None)
                log.warning("gave up on seqs %d..%d of %s/%s", from_seq, holes_above - 1, task, worker_id)
                return 0
        payload = codec.encode(m.ReplayRequest(from_seq=from_seq, max_count=2000, stream=stream))
        replies = self.session.get(keys.replay_key(self.prefix, task, worker_id), payload=payload, timeout=2.0,
                                   consolidation=zenoh.ConsolidationMode.NONE)
        got, first_seq, first_stream = 0, None, None
        for r in replies:
            if r.ok is None:
                continue
            data = r.ok.payload.to_bytes()
            try:
                msg = codec.decode_episode(data, max_payload_bytes=self.cfg.max_payload_bytes)
            except m.ProtocolError as e:  # counted when it first arrived; do not count replays again
                log.debug("replayed episode from %s/%s invalid: %s", task, worker_id, e)
                continue
            if first_seq is None or (msg.stream == stream and msg.seq < first_seq):
                first_seq, first_stream = msg.seq, msg.stream
            if msg.task != task:
                self._reject(task, m.BAD_FIELD, "replayed episode of another task")
                continue
            self.queue.put(msg)
            got += 1
        if stream and first_stream == stream and first_seq is not None and first_seq > from_seq:
            # The worker's cache starts after our gap: those episodes are gone.
            self.queue.put(_MarkLost(task, worker_id, stream, first_seq))
        return got

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        torch.set_num_threads(max(1, self.cfg.num_threads))
        self.restore()
        self.session = zenoh.open(make_zenoh_config(self.cfg.zenoh))
        s, p = self.session, self.prefix
        self._decl.append(s.declare_subscriber(keys.all_episodes_key(p), self.on_episode))
        self._decl.append(s.declare_queryable(keys.all_subgoals_key(p), self.on_subgoal_query))
        self._decl.append(s.declare_queryable(keys.status_key(p), self.on_status_query))
        self._decl.append(s.liveliness().declare_subscriber(keys.worker_presence_pattern(p), self.on_presence,
                                                            history=True))
        for name, fn in (("ingest", self._ingest_loop), ("train", self._train_loop), ("repair", self._repair_loop)):
            t = threading.Thread(target=fn, name=f"hp-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        log.info("planner service up: mode %s, listen %s, connect %s, prefix %s, k %d, strategy %s, warm-up %d",
                 self.cfg.zenoh.mode, self.cfg.zenoh.listen, self.cfg.zenoh.connect, p, self.cfg.planner.k,
                 self.cfg.planner.strategy.value, self.cfg.planner.warmup_episodes)

    def _ingest_loop(self) -> None:
        while True:
            item = self.queue.get()
            if item is None:
                return
            try:
                if isinstance(item, _MarkLost):
                    ts = self.task_state(item.task)
                    with self.ingest_lock:
                        st = ts.tracker.streams.get((item.worker_id, item.stream))
                        if st is not None:
                            st.mark_lost_before(item.seq)
                    continue
                self.apply_episode(item)
            except Exception as e:
                log.exception("ingest failed: %s", e)
                self._reject(getattr(item, "task", None), m.INTERNAL, str(e))

    def status_line(self) -> str:
        parts = []
        for t, ts in list(self.tasks.items()):
            st = ts.stats()
            parts.append(f"{t}: eps {st['episodes_received']} qual {st['qualified']} buf {st['buffer_fill']} "
                         f"steps {st['train_steps']} loss {st['last_loss'] if st['last_loss'] is None else round(st['last_loss'], 3)} "
                         f"ready {st['ready']} rej {st['rejected_total']} dup {st['duplicates']} miss {st['missing']}")
        with self.live_lock:
            nw = len(self.live)
        return f"status: workers {nw}; " + ("; ".join(parts) if parts else "no tasks yet")

    def drain(self, timeout_s: float = 5.0) -> None:
        """Wait until the ingest queue is empty (used at shutdown and by tests)."""
        end = time.monotonic() + timeout_s
        while not self.queue.empty() and time.monotonic() < end:
            time.sleep(0.01)

    def shutdown(self) -> None:
        self.stop.set()
        self.train_wake.set()
        self.repair_wake.set()
        for d in self._decl:
            try:
                d.undeclare()
            except Exception:
                pass
        self._decl.clear()
        self.drain()
        self.queue.put(None)
        for t in self._threads:
            t.join(timeout=10)
        self._threads.clear()
        for ts in list(self.tasks.values()):
            try:
                self.save_checkpoint(ts)
            except Exception as e:
                log.error("final checkpoint of %s failed: %s", ts.task, e)
        if self.session is not None:
            self.session.close()
            self.session = None
        log.info("planner service stopped")

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.shutdown()


class _MarkLost:
    __slots__ = ("task", "worker_id", "stream", "seq")

    def __init__(self, task, worker_id, stream, seq):
        self.task, self.worker_id, self.stream, self.seq = task, worker_id, stream, seq


def run(config: PlannerServiceConfig, stop_event: threading.Event | None = None) -> None:
    """Run the service until ``stop_event`` is set (or forever)."""
    stop_event = stop_event or threading.Event()
    with PlannerService(config) as svc:
        last = time.monotonic()
        while not stop_event.wait(0.2):
            if time.monotonic() - last >= config.status_log_interval_s:
                last = time.monotonic()
                log.info(svc.status_line())
        log.info(svc.status_line())
