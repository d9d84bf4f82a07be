"""What the service keeps for each task, and where every rejected message is counted.

The book is shared by the service's parts: ingest writes it, queries and status read it,
recovery saves and restores it. Counters only grow; nothing a worker sends goes uncounted."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from typing import Any

from planner_service.known_tasks import KNOWN_TASKS, TaskGoals
from planner_service.planner import PlannerHyperParams, PlannerSettings, TaskPlanner
from planner_service.plausible import GoalBounds
from planner_service.seqtrack import SeqTracker
from protocol import keys

log = logging.getLogger("hp.planner")

# Training groups seen per task (from the episodes' `group` info); the oldest is forgotten first.
MAX_GROUPS_PER_TASK = 256
MAX_GROUP_SIZE = 4096
MAX_DISTANCE_THRESHOLD = 1e3  # largest success radius an episode may declare for its task


class TaskState:
    """Everything the service keeps for one task."""

    def __init__(self, task: str):
        self.task = task
        self.planner: TaskPlanner | None = None
        self.bounds: GoalBounds | None = None  # made with the planner, from the task's goal size
        self.tracker = SeqTracker()
        self.rejected: Counter = Counter()
        self.duplicates = 0
        self.replay_invalid: Counter = Counter()  # code -> replies to replay requests that failed validation
        self.received = 0
        self.replayed = 0  # of `received`: came by replay repair, lost on the live path (0 on a sound fabric)
        self.queries = Counter()
        self.last_ckpt_step = 0
        # group id -> {"size": n, "members": {worker_id: rank}}, from each member's latest episode
        self.groups: OrderedDict[str, dict] = OrderedDict()
        self.bad_group_info = 0
        self.bad_threshold_info = 0  # episodes whose threshold info was not a usable radius or angle
        self.threshold_mismatch = 0  # episodes that declared other thresholds than the task's

    def declared_thresholds(self, info: dict[str, Any]) -> tuple[float | None, float | None]:
        """(success radius, orientation success angle) an episode declares for its task's goals (optional info
        `distance_threshold`, `rotation_threshold`), None where absent. A radius that is not a finite number in
        (0, MAX_DISTANCE_THRESHOLD], or an angle not in (0, pi], is counted and ignored."""
        out = []
        for key, limit in (("distance_threshold", MAX_DISTANCE_THRESHOLD), ("rotation_threshold", math.pi)):
            value = info.get(key)
            if value is not None and (type(value) not in (int, float) or not (0.0 < value <= limit)):  # NaN fails
                self.bad_threshold_info += 1
                value = None
            out.append(None if value is None else float(value))
        return out[0], out[1]

    def note_group(self, worker_id: str, info: dict[str, Any]) -> None:
        """Records which training group an episode's worker belongs to (its optional `group`,
        `group_rank` and `group_size` info). Malformed group info is counted and ignored: the
        episode itself is still good."""
        if "group" not in info:
            return
        gid, rank, size = info.get("group"), info.get("group_rank"), info.get("group_size")
        if not (keys.is_name(gid) and type(rank) is int and type(size) is int and 0 <= rank < size <= MAX_GROUP_SIZE):
            self.bad_group_info += 1
            return
        group = self.groups.get(gid)
        if group is None:
            group = self.groups[gid] = {"size": size, "members": {}}
            while len(self.groups) > MAX_GROUPS_PER_TASK:
                self.groups.popitem(last=False)
        self.groups.move_to_end(gid)
        group["size"] = size
        members = group["members"]
        for other in [w for w, r in members.items() if r == rank and w != worker_id]:
            del members[other]  # that rank is now someone else (a member replaced after a restart)
        members[worker_id] = rank
        for w in [w for w, r in members.items() if r >= size]:
            del members[w]  # the group was re-formed smaller

    def stats(self) -> dict[str, Any]:
        p = self.planner
        loss = p.last_loss if p is not None else float("nan")
        return {
            "episodes_received": self.received,
            "rejected": dict(self.rejected),
            "rejected_total": sum(self.rejected.values()),
            "duplicates": self.duplicates,
            "replayed": self.replayed,
            "replay_invalid": dict(self.replay_invalid),
            "missing": self.tracker.missing(),
            "seq_jumps": self.tracker.jumps(),
            "qualified": p.qualified if p else 0,
            "buffer_fill": p.filled if p else 0,
            "train_steps": p.train_steps if p else 0,
            "pending_updates": p.budget if p else 0,
            "training": p.training_account() if p else None,
            "last_loss": None if not math.isfinite(loss) else loss,
            "model_version": p.model_version if p else 0,
            "ready": bool(p.ready) if p else False,
            "ready_after": {"qualified": p.s.warmup_episodes, "train_steps": p.s.min_train_steps} if p else None,
            "goal_dim": p.s.goal_dim if p else None,
            "k": p.s.k if p else None,
            "precision": p.s.precision if p else None,
            "device": p.s.device if p else None,
            "distance_threshold": p.s.distance_threshold if p else None,
            "rotation_threshold": p.s.rotation_threshold if p else None,
            "bad_threshold_info": self.bad_threshold_info,
            "threshold_mismatch": self.threshold_mismatch,
            "goal_bounds": None
            if self.bounds is None or not self.bounds.learned
            else [[float(a), float(b)] for a, b in zip(*self.bounds.box())],
            "queries": dict(self.queries),
            "groups": {
                gid: {"size": g["size"], "members": dict(sorted(g["members"].items(), key=lambda wr: wr[1]))}
                for gid, g in self.groups.items()
            },
            "bad_group_info": self.bad_group_info,
        }


class TaskCatalog:
    """Where a task's settings come from. Its goal size: `--task-settings` goal_dim, else the known-env table
    (known_tasks.py), else its first episode's (an unknown task). Its thresholds: `--task-settings`, else the
    table, else what its first episode declared, else the service-wide ones. A task the operator named (in
    the table or in `--task-settings`) is declared; the rest are unknown, and capped (TaskBook)."""

    def __init__(
        self,
        params: PlannerHyperParams,
        task_settings: dict[str, dict[str, Any]] | None = None,
        known: dict[str, TaskGoals] = KNOWN_TASKS,
    ) -> None:
        self.params = params
        self.task_settings = task_settings or {}
        self.known = known

    def declared(self, task: str) -> bool:
        return task in self.known or task in self.task_settings

    def goal_dim(self, task: str) -> int | None:
        """The task's goal size where the operator or the table fixes it; None: its first episode's."""
        over = self.task_settings.get(task, {})
        if "goal_dim" in over:
            return int(over["goal_dim"])
        known = self.known.get(task)
        return known.goal_dim if known is not None else None

    def source(self, task: str) -> str:
        """Where the task's goals come from, for the log."""
        if "goal_dim" in self.task_settings.get(task, {}):
            return "--task-settings"
        return "the known-env table" if task in self.known else "its first episode (unknown task)"

    def settings(
        self, task: str, goal_dim: int, distance_threshold: float | None = None, rotation_threshold: float | None = None
    ) -> PlannerSettings:
        return PlannerSettings.for_task(
            self.params,
            goal_dim,
            distance_threshold,
            rotation_threshold,
            self.task_settings.get(task),
            self.known.get(task),
        )


class TaskBook:
    """The tasks, and the counters of rejected messages that belong to no task.

    A task is created only by a valid episode (or its checkpoint), and at most `max_tasks` of them, of which
    at most `max_unknown_tasks` not `declared` (TaskCatalog): junk, however much of it, cannot make tasks, and
    any credential can name at most that many tasks of its own. Rejections are logged in full the first
    `LOG_FIRST` times per code, then summed into one line every `LOG_EVERY_S` seconds."""

    LOG_FIRST = 5
    LOG_EVERY_S = 10.0

    def __init__(
        self,
        max_tasks: int = 64,
        max_unknown_tasks: int | None = None,
        declared: Callable[[str], bool] = lambda task: False,
    ) -> None:
        self.tasks: dict[str, TaskState] = {}
        self.max_tasks = max_tasks
        self.max_unknown_tasks = max_unknown_tasks  # None: no cap of their own
        self.declared = declared
        self._lock = threading.Lock()
        self.invalid: Counter = Counter()  # code -> rejected messages of no known task
        self._logged: Counter = Counter()  # code -> rejections logged in full
        self._unlogged: Counter = Counter()  # code -> rejections since the last summary line
        self._last_summary = time.monotonic()

    def find(self, task: str) -> TaskState | None:
        return self.tasks.get(task)

    def create(self, task: str) -> TaskState | None:
        """The task's state, made if it is new; None when the book is full (the caller rejects: `full_reason`)."""
        st = self.tasks.get(task)
        if st is None:
            keys.check_chunk(task, "task")  # a task name becomes a checkpoint directory
            with self._lock:
                st = self.tasks.get(task)
                if st is None:
                    if self.full_reason(task) is not None:
                        return None
                    st = self.tasks[task] = TaskState(task)
        return st

    def unknown_tasks(self) -> int:
        return sum(not self.declared(t) for t in self.tasks)

    def full_reason(self, task: str) -> str | None:
        """Why a new task of this name cannot be made (None: it can)."""
        if len(self.tasks) >= self.max_tasks:
            return f"the planner serves {self.max_tasks} tasks already (--max-tasks)"
        if (
            self.max_unknown_tasks is not None
            and not self.declared(task)
            and self.unknown_tasks() >= self.max_unknown_tasks
        ):
            return (
                f"{task!r} is neither a known env nor in --task-settings, and the planner serves "
                f"{self.max_unknown_tasks} such tasks already (--max-unknown-tasks)"
            )
        return None

    def reject(self, task: str | None, code: str, message: str) -> None:
        """Counts a rejected message under its task if that task exists, else under `invalid`."""
        st = self.tasks.get(task) if task is not None else None
        if st is not None:
            st.rejected[code] += 1
        else:
            self.invalid[code] += 1
        if self._logged[code] < self.LOG_FIRST:
            self._logged[code] += 1
            more = (
                " (further ones of this code are summed every %.0f s)" if self._logged[code] == self.LOG_FIRST else ""
            )
            log.warning(
                "rejected (task %s): %s: %s" + more,
                ascii(task),
                code,
                ascii(message[:300]),
                *([self.LOG_EVERY_S] if more else []),
            )
        else:
            self._unlogged[code] += 1
        self.log_summary()

    def log_summary(self, force: bool = False) -> None:
        """One line with the rejections not logged one by one, at most every LOG_EVERY_S seconds."""
        now = time.monotonic()
        if self._unlogged and (force or now - self._last_summary >= self.LOG_EVERY_S):
            counts, self._unlogged = self._unlogged, Counter()
            log.warning(
                "rejected in the last %.0f s: %s",
                now - self._last_summary,
                ", ".join(f"{c} {n}" for c, n in sorted(counts.items())),
            )
        if force or now - self._last_summary >= self.LOG_EVERY_S:
            self._last_summary = now
