"""PlannerClient: ask the planner for subgoals with a deadline, publish finished episodes.

Delivery of episodes (see PROTOCOL.md, "Delivery guarantee"): each client keeps its last
``episode_cache_size`` encoded episodes and answers replay queries on ``{prefix}/{task}/replay/{worker_id}``;
the planner asks live workers (found by their liveliness token) to resend what it has not seen, and
deduplicates by (worker_id, stream, seq). Kept in memory, they die with the process, whose successor starts a
new stream; kept in an outbox directory (`outbox_dir`, protocol/outbox.py), they outlive it: a client opened
on the same directory continues the stream and replays them.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from protocol import codec, keys
from protocol import messages as m
from protocol.outbox import Outbox

log = logging.getLogger("hp.client")


@dataclass(frozen=True)
class Plan:
    subgoals: np.ndarray  # (k, goal_dim) float32
    model_version: int
    train_steps: int


class PlannerClient:
    def __init__(
        self,
        session: zenoh.Session,
        task: str,
        *,
        prefix: str = "hp",
        worker_id: str | None = None,
        timeout_s: float = 0.05,
        episode_cache_size: int = 10_000,
        max_payload_bytes: int = codec.DEFAULT_MAX_PAYLOAD_BYTES,
        plausible: Callable[[np.ndarray], bool] | None = None,
        outbox_dir: str | Path | None = None,
    ):
        """`outbox_dir`: keep the published episodes in files there (protocol/outbox.py), so that a client opened
        on it later (this worker restarted) continues the stream and replays them; it needs `worker_id`. Raises
        outbox.OutboxInUse while another process holds that directory. None: in memory, for this instance."""
        self.session = session
        self.task = keys.check_chunk(task, "task")
        self.prefix = keys.check_prefix(prefix)
        self.timeout_s = float(timeout_s)
        self.max_payload_bytes = max_payload_bytes
        self._outbox: Outbox | None = None
        if outbox_dir is not None:
            if worker_id is None:
                raise ValueError("an outbox needs a worker id: its stream goes on under that name after a restart")
            self._outbox = Outbox(
                outbox_dir,
                episode_cache_size,
                owner=f"{self.prefix}/{self.task}/{keys.check_chunk(worker_id, 'worker id')}",
                max_frame_bytes=max_payload_bytes,
            )
            self.stream = self._outbox.stream  # a restarted worker's client goes on with its stream
        else:
            self.stream = secrets.token_hex(4)  # one per client instance: a restarted worker starts a new stream
        # error.bad_reply: replies that are no answer to their request (not a reply message, subgoals of another
        # shape, NaN, outside `plausible`), from whatever answered on the subgoal key; the query goes on without.
        self.counters: dict[str, int] = {
            "ok": 0,
            "not_ready": 0,
            "timeout": 0,
            "error": 0,
            "no_reply": 0,
            "published": 0,
            "replayed": 0,
            "replay_wildcard_ignored": 0,
            "error.bad_reply": 0,
        }
        self.last_error: m.ErrorReply | None = None
        # Whether a reply's subgoals (k, goal size) lie where this task's goals can be (the worker's learned box);
        # None: any finite values.
        self.plausible = plausible
        self._seq = 0
        self._lock = threading.Lock()
        self._cache: deque[tuple[int, bytes]] = deque(maxlen=max(1, int(episode_cache_size)))
        if self._outbox is not None:
            self._seq = self._outbox.next_seq
            self.counters["outbox_errors"] = 0
            kept = self._outbox.seqs()
            if kept:
                log.info(
                    "outbox %s: %d episodes of stream %s kept (seqs %d..%d), replayed on request; new ones from seq %d",
                    self._outbox.directory,
                    len(kept),
                    self.stream,
                    kept[0],
                    kept[-1],
                    self._seq,
                )
        self._subgoals_key = keys.subgoals_key(self.prefix, self.task)
        self._publisher = None
        self._token = None
        self._replay_q = None
        self.worker_id: str | None = None
        if worker_id is not None:
            self._announce(keys.check_chunk(worker_id, "worker id"))

    # ------------------------------------------------------------ presence + replay
    def _announce(self, worker_id: str) -> None:
        self.worker_id = worker_id
        self._token = self.session.liveliness().declare_token(
            keys.worker_presence_key(self.prefix, self.task, worker_id)
        )
        self._replay_q = self.session.declare_queryable(
            keys.replay_key(self.prefix, self.task, worker_id), self._on_replay
        )

    def _on_replay(self, query: zenoh.Query) -> None:
        try:
            if not keys.is_concrete(str(query.key_expr)):
                # Not addressed to this worker (`hp/**` would have every worker resend its cache): no reply,
                # so the planner's one answer to such a query stays the only one.
                self.counters["replay_wildcard_ignored"] += 1
                return
            req = codec.decode_replay_request(query.payload.to_bytes() if query.payload is not None else b"")
            from_seq = req.from_seq if req.stream == self.stream else 0
            limit = min(req.max_count, m.MAX_REPLAY_EPISODES)
            # What to send is picked under the publishing lock: an episode is appended and put under it, so
            # nothing is replayed ahead of its live put. Reading it back (outbox: from disk) needs no lock.
            with self._lock:
                if self._outbox is not None:
                    picked = self._outbox.select(from_seq, limit)
                else:
                    items = [(seq, data) for seq, data in self._cache if seq >= from_seq][:limit]
            if self._outbox is not None:
                items = self._outbox.read(picked)
                self._count_outbox_errors()
            n = 0
            for _seq, data in items:
                query.reply(query.key_expr, data)
                n += 1
            self.counters["replayed"] += n
        except m.ProtocolError as e:
            query.reply_err(codec.error_bytes(e.code, e.message))
        except Exception as e:  # never raise into Zenoh
            log.warning("replay query failed: %s", e)

    # ------------------------------------------------------------ subgoals
    def plan(
        self, start: np.ndarray, goal: np.ndarray, k: int | None = None, timeout_s: float | None = None
    ) -> Plan | None:
        return self.plan_many(np.asarray(start)[None], np.asarray(goal)[None], k=k, timeout_s=timeout_s)[0]

    def plan_many(
        self, starts: np.ndarray, goals: np.ndarray, k: int | None = None, timeout_s: float | None = None
    ) -> list[Plan | None]:
        starts = np.atleast_2d(np.asarray(starts, np.float32))
        goals = np.atleast_2d(np.asarray(goals, np.float32))
        if starts.shape != goals.shape:
            raise ValueError(f"starts {starts.shape} and goals {goals.shape} differ")
        timeout = self.timeout_s if timeout_s is None else float(timeout_s)
        t0 = time.monotonic()
        handlers = []
        for s, g in zip(starts, goals):
            payload = codec.encode(m.SubgoalRequest(task=self.task, start=s, goal=g, k=k, deadline_ms=timeout * 1e3))
            try:
                handlers.append(self.session.get(self._subgoals_key, payload=payload, timeout=max(timeout, 1e-3)))
            except Exception as e:
                log.debug("get failed: %s", e)
                handlers.append(None)
        return [self._collect(h, t0, timeout, goal_dim=goals.shape[1], k=k) for h in handlers]

    def _collect(self, handler, t0: float, timeout: float, *, goal_dim: int, k: int | None) -> Plan | None:
        """The query's outcome from its first usable reply. A bad reply (`_bad_reply`) is counted and passed
        over: a later good one (the planner's, beside a rogue or broken queryable) still counts."""
        if handler is None:
            self.counters["error"] += 1
            return None
        result: Plan | None = None
        outcome = None
        bad = 0
        try:
            for reply in handler:
                if outcome is not None:
                    continue
                if reply.ok is not None:
                    payload = reply.ok.payload.to_bytes()
                else:
                    payload = reply.err.payload.to_bytes()
                try:
                    msg = codec.decode_reply(payload, max_payload_bytes=self.max_payload_bytes)
                except m.ProtocolError as e:
                    if reply.err is not None:  # e.g. Zenoh's own "Timeout" error reply
                        outcome = "timeout" if b"imeout" in payload else "error"
                    else:
                        bad += 1
                        self._bad_reply(f"{e.code}: {e.message}")
                    continue
                if isinstance(msg, m.ErrorReply):
                    outcome, self.last_error = "error", msg
                    self._count_error_code(msg.code)
                elif not msg.ready:
                    outcome = "not_ready"
                else:
                    why = self._unfit(msg, goal_dim, k)
                    if why is not None:
                        bad += 1
                        self._bad_reply(why)
                        continue
                    outcome = "ok"
                    result = Plan(subgoals=msg.subgoals, model_version=msg.model_version, train_steps=msg.train_steps)
        except Exception as e:
            log.debug("reply handling failed: %s", e)
            outcome = outcome or "error"
            result = None
        if outcome is None:
            if bad:
                outcome = "error"
            else:
                outcome = "timeout" if time.monotonic() - t0 >= 0.9 * timeout else "no_reply"
        self.counters[outcome] += 1
        return result

    def _unfit(self, msg: m.SubgoalReply, goal_dim: int, k: int | None) -> str | None:
        """Why a ready reply's subgoals cannot be this request's plan (None: they can): (k, goal size) with the k
        asked for (or, asked for none, the k the reply states, 1..MAX_K), finite (decode_reply checked), where
        the task's goals can be (`plausible`)."""
        sg = msg.subgoals
        want_k = k if k is not None else msg.k
        if not 1 <= want_k <= codec.MAX_K or sg.shape != (want_k, goal_dim):
            return (
                f"subgoals of shape {list(sg.shape)} for a request of goal size {goal_dim} and k "
                f"{k if k is not None else 'unset'} (the reply says k {msg.k})"
            )
        if not np.isfinite(sg).all():
            return "subgoals contain NaN or inf"
        if self.plausible is not None and not self.plausible(sg):
            return f"subgoals outside the task's plausible goals (largest magnitude {float(np.abs(sg).max()):.3g})"
        return None

    def _bad_reply(self, why: str) -> None:
        n = self.counters["error.bad_reply"] = self.counters["error.bad_reply"] + 1
        self.last_error = m.ErrorReply(code="bad_reply", message=why)
        # Logged the first times and then every 1,000th: a rogue queryable answers every query.
        if n <= 5 or n % 1000 == 0:
            log.warning(
                "bad subgoal reply on %s (%d so far; the episode acts on its own goal): %s",
                self._subgoals_key,
                n,
                why[:300],
            )

    def _count_error_code(self, code: str) -> None:
        # Beside the total, one counter per code: a worker's first queries, sent before the
        # planner has any episode of the task, get "unknown_task"; that is not a fault.
        key = f"error.{code}"
        self.counters[key] = self.counters.get(key, 0) + 1

    # ------------------------------------------------------------ episodes
    def publish_episode(self, achieved_goals: np.ndarray, desired_goal: np.ndarray, success: bool, **extra) -> int:
        if self.worker_id is None:
            self._announce("anon-" + secrets.token_hex(4))
        for k, v in extra.items():
            if not isinstance(v, (str, int, float, bool)):
                raise ValueError(f"extra field {k!r} must be a scalar (str, int, float, bool), got {type(v).__name__}")
        ag = np.asarray(achieved_goals, np.float32)
        if ag.ndim != 2 or ag.shape[0] < 2:
            raise ValueError(f"achieved_goals must be (T+1 >= 2, goal_dim), got {ag.shape}")
        with self._lock:
            seq = self._seq
            self._seq += 1
            msg = m.EpisodeMsg(
                task=self.task,
                worker_id=self.worker_id,
                seq=seq,
                achieved_goals=ag,
                desired_goal=np.asarray(desired_goal, np.float32),
                success=bool(success),
                length=ag.shape[0] - 1,
                stream=self.stream,
                info=dict(extra),
            )
            data = codec.encode(msg)
            if len(data) > self.max_payload_bytes:
                raise ValueError(f"episode of {len(data)} bytes exceeds max_payload_bytes={self.max_payload_bytes}")
            if self._outbox is not None:
                self._outbox.append(seq, data)  # written and flushed before the put: a crash after it loses nothing
                self._count_outbox_errors()
            else:
                self._cache.append((seq, data))
            if self._publisher is None:
                self._publisher = self.session.declare_publisher(
                    keys.episodes_key(self.prefix, self.task),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                )
            # Put under the lock the replay handler takes to read the cache: a replay can then never send an
            # episode ahead of its live put (the planner would count it as fetched by repair, the put a duplicate).
            self._publisher.put(data)
        self.counters["published"] += 1
        return seq

    def _count_outbox_errors(self) -> None:
        c = self._outbox.counters
        self.counters["outbox_errors"] = c["write_errors"] + c["read_errors"]

    # ------------------------------------------------------------ status
    def status(self, timeout_s: float = 1.0) -> dict | None:
        try:
            for reply in self.session.get(keys.status_key(self.prefix), timeout=timeout_s):
                if reply.ok is not None:
                    return codec.decode_status(reply.ok.payload.to_bytes()).to_dict()
        except Exception as e:
            log.debug("status failed: %s", e)
        return None

    # ------------------------------------------------------------ lifecycle
    def close(self) -> None:
        for obj in (self._replay_q, self._token, self._publisher):
            if obj is not None:
                try:
                    obj.undeclare()
                except Exception:
                    pass
        self._replay_q = self._token = self._publisher = None
        if self._outbox is not None:
            self._outbox.close()  # after the queryable: no replay reads it any more

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
