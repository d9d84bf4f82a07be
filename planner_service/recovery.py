"""Getting back what a crash or a lossy network took.

- Checkpoints: each task's planner, seq tracker and counters, saved as training goes and
  restored at start (a bad checkpoint is logged and skipped, never fatal).
- Replay repair: workers announce themselves with a liveliness token and keep their recent
  episodes; the repair thread asks a worker to resend what the service has not seen, when a
  gap shows up in its sequence numbers and, for quiet workers, every `repair_interval_s`.
  A worker restarted on its outbox (protocol/outbox.py) goes on with its stream, so what its
  predecessor published unheard is asked for like any other gap: from the stream's first unseen
  seq, when its token appears and when its next live episode leaves a hole.
  A gap that several replays do not fill is given up and counted as missing.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import zenoh

from planner_service import checkpoint as ckpt
from planner_service.ingest import Ingest, MarkLost
from planner_service.planner import PlannerSettings, TaskPlanner
from planner_service.plausible import GoalBounds
from planner_service.seqtrack import SeqTracker
from planner_service.tasks import TaskBook, TaskState
from protocol import codec, keys
from protocol import messages as m

log = logging.getLogger("hp.planner")

GIVE_UP_AFTER_REPLAYS = 3
MAX_LIVE_WORKERS = 10_000  # presence tokens tracked (and swept for replays); more are counted and ignored


class UnusableCheckpoint(Exception):
    """A task's checkpoint file that no restart could use: it is set aside, the task starts fresh."""


class Checkpoints:
    def __init__(
        self,
        root: Path | None,
        book: TaskBook,
        ingest_lock: threading.Lock,
        keep_snapshots: bool,
        settings_for: Callable[[str, int, float | None, float | None], PlannerSettings],
        goal_dim_for: Callable[[str], int | None] = lambda task: None,
    ) -> None:
        self.root = root
        self.book = book
        self.ingest_lock = ingest_lock
        self.keep_snapshots = keep_snapshots
        self.settings_for = settings_for
        self.goal_dim_for = goal_dim_for  # TaskCatalog.goal_dim: a known task's goal size, which a checkpoint must have

    def restore(self) -> None:
        """Every task's checkpoint, where it can be used. One that cannot (unreadable, torn, of another goal size
        than its known env's) is logged with the reason and moved aside (`ckpt.set_aside`), and the task starts
        fresh: its workers' episodes train it again. A checkpoint is never a reason for the service not to start."""
        if not self.root:
            return
        for task in ckpt.list_tasks(self.root):
            path = ckpt.task_dir(self.root, task) / ckpt.FILE_NAME
            try:
                keys.check_chunk(task, "task")
                if task not in self.book.tasks and self.book.full_reason(task) is not None:
                    log.error("checkpoint of task %s not restored: %s", task, self.book.full_reason(task))
                    continue
                ts = self._restore_task(task, path)
            except Exception as e:  # whatever is wrong with the file: the service starts, the task fresh
                self.book.tasks.pop(task, None)
                try:
                    aside = ckpt.set_aside(path).name
                except OSError as move_error:
                    aside = f"nowhere ({move_error})"
                log.error(
                    "could not restore the checkpoint of task %s: %s. Moved to %s; the task starts fresh",
                    task,
                    e,
                    aside,
                )
                continue
            p = ts.planner
            log.info("restored %s: buffer %d, train steps %d, qualified %d", task, p.filled, p.train_steps, p.qualified)

    def _restore_task(self, task: str, path: Path) -> TaskState:
        try:
            state = ckpt.load(path)
            saved = state["planner"]
            goal_dim = int(saved["settings_goal_dim"])
        except Exception as e:
            raise UnusableCheckpoint(
                f"{path} is not a readable planner checkpoint ({type(e).__name__}: {str(e)[:200]})"
            ) from None
        want = self.goal_dim_for(task)
        if want is not None and want != goal_dim:
            raise UnusableCheckpoint(
                f"{path} has goal size {goal_dim}, but {task}'s goals have {want} (the known-env "
                f"table or --task-settings): the task was squatted by a wrong first episode"
            )
        # Older checkpoints have no thresholds of their own: they keep the service-wide ones. A known task's come
        # from the table (settings_for), whatever its checkpoint was made with.
        radius, angle = saved.get("settings_distance_threshold"), saved.get("settings_rotation_threshold")
        p = TaskPlanner(self.settings_for(task, goal_dim, radius, angle))
        if radius is not None and (radius, angle) != (p.s.distance_threshold, p.s.rotation_threshold):
            log.warning(
                "checkpoint of %s was made with distance threshold %s, rotation threshold %s; it goes on "
                "with the task's own, %s and %s",
                task,
                radius,
                angle,
                p.s.distance_threshold,
                p.s.rotation_threshold,
            )
        try:
            p.load_state_dict(saved)
            bounds = GoalBounds(p.s.goal_dim)
            if "bounds" in state:  # older checkpoints learn them again
                bounds.load(state["bounds"])
            tracker = SeqTracker()
            tracker.load(state["tracker"])
            counts = (
                int(state["received"]),
                int(state["duplicates"]),
                int(state.get("replayed", 0)),
                Counter({k: int(v) for k, v in state["rejected"].items()}),
            )
        except Exception as e:
            raise UnusableCheckpoint(
                f"{path} does not fit {task}'s planner ({type(e).__name__}: {str(e)[:200]})"
            ) from None
        ts = self.book.create(task)
        ts.planner, ts.bounds, ts.tracker = p, bounds, tracker
        ts.received, ts.duplicates, ts.replayed, ts.rejected = counts  # older checkpoints did not count `replayed`
        ts.last_ckpt_step = p.train_steps
        return ts

    def save(self, ts: TaskState) -> None:
        if not self.root or ts.planner is None:
            return
        remote = ts.planner.fetch_remote_state()  # a trainer process's answer: not under the ingest lock
        with self.ingest_lock:
            state = {
                "planner": ts.planner.state_dict(remote),
                "tracker": ts.tracker.state(),
                "received": ts.received,
                "duplicates": ts.duplicates,
                "replayed": ts.replayed,
                "rejected": dict(ts.rejected),
                "task": ts.task,
                "bounds": ts.bounds.state(),
            }
        path = ckpt.save(self.root, ts.task, state)
        ts.last_ckpt_step = state["planner"]["train_steps"]
        if self.keep_snapshots:
            ckpt.keep_snapshot(path, ts.last_ckpt_step)
        log.info("checkpoint %s at train step %d", ts.task, ts.last_ckpt_step)


class Repair:
    """Worker presence (liveliness tokens) and the replay-repair thread."""

    def __init__(
        self,
        prefix: str,
        book: TaskBook,
        ingest: Ingest,
        repair_interval_s: float,
        max_payload_bytes: int,
        stop: threading.Event,
    ) -> None:
        self.prefix = prefix
        self.book = book
        self.ingest = ingest
        self.repair_interval_s = repair_interval_s
        self.max_payload_bytes = max_payload_bytes
        self.stop = stop
        self.session: zenoh.Session | None = None
        self.live: set[tuple[str, str]] = set()  # (task, worker_id) with a live presence token
        self.live_lock = threading.Lock()
        self.wake = threading.Event()
        self.due: set[tuple[str, str]] = set()
        self._tries: dict[tuple[str, str, str], tuple[int, int]] = {}

    def live_workers(self) -> set[tuple[str, str]]:
        with self.live_lock:
            return set(self.live)

    def request(self, task: str, worker_id: str) -> None:
        """Asks the repair thread to replay from this worker soon (a gap was seen)."""
        self.due.add((task, worker_id))
        self.wake.set()

    def on_presence(self, sample: zenoh.Sample) -> None:
        try:
            tw = keys.parse_presence(self.prefix, str(sample.key_expr))
            if tw is None:
                return
            with self.live_lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    if len(self.live) >= MAX_LIVE_WORKERS and tw not in self.live:
                        self.book.invalid["presence:too_many_workers"] += 1
                        return
                    self.live.add(tw)
                    self.due.add(tw)
                    self.wake.set()
                else:
                    self.live.discard(tw)
        except Exception:
            log.exception("presence callback failed")

    def run(self) -> None:
        """The repair thread's loop, until `stop` is set."""
        last_sweep = 0.0
        while not self.stop.is_set():
            self.wake.wait(0.2)
            self.wake.clear()
            if self.stop.is_set():
                return
            due, self.due = self.due, set()
            now = time.monotonic()
            if now - last_sweep >= self.repair_interval_s:
                last_sweep = now
                # Workers whose episodes are flowing need no sweep: a loss among them shows up as a hole (which
                # triggers a repair) when the next one arrives. Sweep the quiet ones, for losses at the tail.
                due |= {
                    tw
                    for tw in self.live_workers()
                    if now - self.ingest.last_heard.get(tw, 0.0) >= self.repair_interval_s
                }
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
        ts = self.book.find(task)
        with self.ingest.lock:
            latest = ts.tracker.latest_stream(worker_id) if ts is not None else None
            stream, from_seq = (latest[0], latest[1].hi) if latest else ("", 0)
            holes_above = min(latest[1].above) if latest and latest[1].above else None
        if stream:
            # A gap that several replays did not fill (e.g. the episode was invalid, or evicted) is given up.
            key = (task, worker_id, stream)
            last_hi, tries = self._tries.get(key, (-1, 0))
            tries = tries + 1 if last_hi == from_seq and holes_above is not None else 0
            if len(self._tries) >= 2 * MAX_LIVE_WORKERS and key not in self._tries:
                self._tries.clear()  # retry counts only: clearing them costs at most a few extra replays
            self._tries[key] = (from_seq, tries)
            if tries >= GIVE_UP_AFTER_REPLAYS:
                self.ingest.enqueue(MarkLost(task, worker_id, stream, holes_above))
                self._tries.pop(key, None)
                log.warning("gave up on seqs %d..%d of %s/%s", from_seq, holes_above - 1, task, worker_id)
                return 0
        payload = codec.encode(m.ReplayRequest(from_seq=from_seq, max_count=m.MAX_REPLAY_EPISODES, stream=stream))
        replies = self.session.get(
            keys.replay_key(self.prefix, task, worker_id),
            payload=payload,
            timeout=2.0,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        got, first_seq, first_stream, read = 0, None, None, 0
        for r in replies:
            if r.ok is None:
                continue
            read += 1
            if read > m.MAX_REPLAY_EPISODES:  # more than was asked for: the rest is not read
                self.book.invalid["replay:too_many_replies"] += 1
                break
            data = r.ok.payload.to_bytes()
            try:
                msg = codec.decode_episode(data, max_payload_bytes=self.max_payload_bytes)
            except m.ProtocolError as e:  # not in `rejected` again (it was, if it ever arrived), but counted
                if ts is not None:
                    ts.replay_invalid[e.code] += 1
                else:
                    self.book.invalid["replay:" + e.code] += 1
                log.debug("replayed episode from %s/%s invalid: %s", task, worker_id, e)
                continue
            if first_seq is None or (msg.stream == stream and msg.seq < first_seq):
                first_seq, first_stream = msg.seq, msg.stream
            if msg.task != task:
                self.book.reject(task, m.BAD_FIELD, "replayed episode of another task")
                continue
            self.ingest.enqueue(msg, replayed=True)
            got += 1
        if stream and first_stream == stream and first_seq is not None and first_seq > from_seq:
            # The worker's cache starts after our gap: those episodes are gone.
            self.ingest.enqueue(MarkLost(task, worker_id, stream, first_seq))
        return got
