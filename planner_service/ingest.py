"""Episodes in. Zenoh's callback thread only decodes and validates (`submit_payload`); one
ingest thread then applies the episodes in arrival order: dedup by (worker, stream, seq),
the task's planner buffers, the worker's training group. A gap in a worker's sequence numbers
is handed to replay repair (recovery.py), which feeds what it recovers back through here."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from planner_service.planner import PlannerSettings, TaskPlanner
from planner_service.plausible import GoalBounds
from planner_service.tasks import TaskBook
from protocol import codec
from protocol import messages as m

log = logging.getLogger("hp.planner")

MAX_LAST_HEARD = 100_000  # (task, worker) pairs whose last episode time is kept for the repair sweep


@dataclass(frozen=True)
class MarkLost:
    """Ingest-thread order: seqs below `seq` of this worker's stream are gone for good (counted missing)."""

    task: str
    worker_id: str
    stream: str
    seq: int


@dataclass(frozen=True)
class Replayed:
    """An episode that came back by replay repair, not on the live path (counted apart: `replayed`)."""

    msg: m.EpisodeMsg


class Ingest:
    def __init__(
        self,
        book: TaskBook,
        settings_for: Callable[[str, int, float | None, float | None], PlannerSettings],
        max_payload_bytes: int,
        max_queue: int,
        on_qualified: Callable[[], None],
        on_gap: Callable[[str, str], None],
        max_queue_bytes: int = 256 * 2**20,
        goal_dim_for: Callable[[str], int | None] = lambda task: None,
        goals_source: Callable[[str], str] = lambda task: "its first episode",
    ) -> None:
        self.book = book
        self.settings_for = settings_for  # task, goal size, declared radius, angle -> a new task's planner settings
        # A task's goal size where the operator or the known-env table fixes it (TaskCatalog.goal_dim); None:
        # its first valid episode's.
        self.goal_dim_for = goal_dim_for
        self.goals_source = goals_source
        self.max_payload_bytes = max_payload_bytes
        self.max_queue = max_queue
        self.max_queue_bytes = max_queue_bytes
        self._queued_bytes = 0  # achieved-goal bytes of the episodes in the queue
        self._bytes_lock = threading.Lock()
        self.on_qualified = on_qualified  # an episode qualified: training has work
        self.on_gap = on_gap  # (task, worker_id) has a hole in its seqs: ask it to replay
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.lock = threading.Lock()  # held while an episode is applied, and while a task is snapshotted
        self.last_heard: dict[tuple[str, str], float] = {}  # (task, worker_id) -> monotonic time of its last episode

    # ---- any thread: decode, validate, enqueue -----------------------------------------------
    def submit_payload(self, task: str | None, payload: bytes) -> None:
        """An episode's bytes as published on `task`'s key (None: the key was no task's episodes key, a
        wildcard put say, and the episode is rejected with `bad_key`)."""
        try:
            if task is None:
                raise m.ProtocolError(m.BAD_KEY, "episodes are put on {prefix}/{task}/episodes, one task, no wildcard")
            msg = codec.decode_episode(payload, max_payload_bytes=self.max_payload_bytes)
            if msg.task != task:
                raise m.ProtocolError(m.BAD_FIELD, f"episode task {msg.task!r} does not match key task {task!r}")
        except m.ProtocolError as e:
            self.book.reject(task, e.code, e.message)
            return
        # A valid episode makes its task at once, so a bad one right behind it is counted under the task.
        if self.book.create(msg.task) is None:
            self._refuse_task(msg.task)
            return
        self._heard(msg.task, msg.worker_id)
        nbytes = msg.achieved_goals.nbytes
        with self._bytes_lock:
            full = self.queue.qsize() >= self.max_queue or self._queued_bytes + nbytes > self.max_queue_bytes
            if not full:
                self._queued_bytes += nbytes
        if full:
            self.book.reject(msg.task, m.OVERLOADED, "ingest queue full")
            return
        self.queue.put(msg)

    def _heard(self, task: str, worker_id: str) -> None:
        self.last_heard[(task, worker_id)] = time.monotonic()
        if len(self.last_heard) > MAX_LAST_HEARD:  # forget the half heard from longest ago
            keep = sorted(self.last_heard.items(), key=lambda kv: kv[1])[len(self.last_heard) // 2 :]
            self.last_heard = dict(keep)

    def enqueue(self, item: m.EpisodeMsg | MarkLost, replayed: bool = False) -> None:
        """A decoded episode (a replayed one: at most one replay's worth) or a MarkLost, applied in order
        with the rest."""
        if isinstance(item, m.EpisodeMsg):
            with self._bytes_lock:
                self._queued_bytes += item.achieved_goals.nbytes
            if replayed:
                item = Replayed(item)
        self.queue.put(item)

    @property
    def queued_bytes(self) -> int:
        return self._queued_bytes

    # ---- the ingest thread ---------------------------------------------------------------------
    def apply(self, msg: m.EpisodeMsg, replayed: bool = False) -> None:
        ts = self.book.create(msg.task)
        if ts is None:
            self._refuse_task(msg.task)
            return
        d = msg.achieved_goals.shape[1]
        with self.lock:
            # The seq is resolved even if the episode is then rejected, so a rejected episode is not a gap.
            if not ts.tracker.observe(msg.worker_id, msg.stream, msg.seq):
                ts.duplicates += 1
                return
            st = ts.tracker.streams.get((msg.worker_id, msg.stream))
            had_holes = st is not None and st.holes() > 0
            # A known task's goal size is the table's (or --task-settings'), also before its first episode: an
            # episode that says otherwise cannot make itself the task's.
            want = ts.planner.s.goal_dim if ts.planner is not None else self.goal_dim_for(msg.task)
            if want is not None and want != d:
                self.book.reject(
                    msg.task,
                    m.GOAL_SIZE_MISMATCH,
                    f"episode of {msg.worker_id} has goal size {d}, the task's goals have {want}",
                )
                return
            radius, angle = ts.declared_thresholds(msg.info)
            if ts.planner is None:
                ts.planner = TaskPlanner(self.settings_for(msg.task, d, radius, angle))
                ts.bounds = GoalBounds(d)
                s = ts.planner.s
                log.info(
                    "new task %s: goal size %d, k %d, distance threshold %g%s, from %s",
                    msg.task,
                    d,
                    s.k,
                    s.distance_threshold,
                    f", rotation threshold {s.rotation_threshold:g} rad" if s.rotation_threshold is not None else "",
                    self.goals_source(msg.task),
                )
            if (radius is not None and radius != ts.planner.s.distance_threshold) or (
                angle is not None and angle != ts.planner.s.rotation_threshold
            ):
                ts.threshold_mismatch += 1  # the episode is still good; the task keeps its thresholds
            if not ts.bounds.admits(msg.achieved_goals):
                lo, hi = ts.bounds.box()
                self.book.reject(
                    msg.task,
                    m.IMPLAUSIBLE,
                    f"achieved goals of {msg.worker_id} leave the task's plausible "
                    f"range {np.round(lo, 3).tolist()}..{np.round(hi, 3).tolist()}",
                )
                return
            ts.bounds.observe(msg.achieved_goals)
            ts.received += 1
            ts.replayed += int(replayed)
            ts.note_group(msg.worker_id, msg.info)
            qualified = ts.planner.ingest(msg.achieved_goals)
        if qualified:
            self.on_qualified()
        if had_holes:
            self.on_gap(msg.task, msg.worker_id)

    def _refuse_task(self, task: str) -> None:
        why = self.book.full_reason(task) or f"the planner serves {self.book.max_tasks} tasks already"
        self.book.reject(None, m.TOO_MANY_TASKS, f"{why}; episode of {task!r} not taken")

    def mark_lost(self, item: MarkLost) -> None:
        ts = self.book.find(item.task)
        if ts is None:
            return
        with self.lock:
            st = ts.tracker.streams.get((item.worker_id, item.stream))
            if st is not None:
                st.mark_lost_before(item.seq)

    def run(self) -> None:
        """The ingest thread's loop, until `stop()`."""
        while True:
            item = self.queue.get()
            if item is None:
                return
            try:
                if isinstance(item, MarkLost):
                    self.mark_lost(item)
                else:
                    msg = item.msg if isinstance(item, Replayed) else item
                    with self._bytes_lock:
                        self._queued_bytes -= msg.achieved_goals.nbytes
                    self.apply(msg, replayed=isinstance(item, Replayed))
            except Exception as e:
                log.exception("ingest failed: %s", e)
                self.book.reject(getattr(getattr(item, "msg", item), "task", None), m.INTERNAL, str(e))

    def drain(self, timeout_s: float = 5.0) -> None:
        """Waits until the queue is empty (at shutdown, and in tests)."""
        end = time.monotonic() + timeout_s
        while not self.queue.empty() and time.monotonic() < end:
            time.sleep(0.01)

    def stop(self) -> None:
        self.queue.put(None)
