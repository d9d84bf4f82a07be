"""The planner service: its Zenoh edge and its threads. ``run(config, stop_event)`` runs until stopped.

    episodes ──> ingest.py (decode, validate; one thread: dedup, planner buffers) ──> trainer.py (a child
                     ^                                                                   │ process; or a thread)
    recovery.py: replay repair from live workers; checkpoints ◄──────────────────────────┘
    queries.py:  subgoals from each task's inference snapshot, in batches; status

Threads: Zenoh callbacks only decode, validate and enqueue episodes, and queue subgoal queries; one query
thread answers the queries waiting, a task's in one forward pass; one ingest thread owns dedup + buffers;
the trainer process spends the update budget (two threads feed it rows and install its weights; one
checkpoint thread saves each task every `checkpoint_every` train steps); with `--trainer thread`, one
training thread trains and checkpoints here; one repair thread asks live workers to replay episodes the
service has not seen.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import torch
import zenoh

from hp_common.accel import resolve_compute
from hp_common.memory import trim_heap
from planner_service.config import PlannerServiceConfig
from planner_service.ingest import Ingest
from planner_service.planner import PlannerSettings, parse_task_settings
from planner_service.queries import Queries
from planner_service.recovery import Checkpoints, Repair
from planner_service.series import PlannerSeries
from planner_service.tasks import TaskBook, TaskCatalog, TaskState
from planner_service.trainer import TRAIN_CHUNK, TrainerProcess
from protocol import keys
from protocol.zenoh_config import listened_endpoints, make_zenoh_config

# Why hp-planner's --precision auto stays fp32 on a bf16 CPU: LSTMs of 64 units on batches of 128 are too small for
# bf16 matmuls to pay (docs/results.md, bf16 section: the train step measured no faster); --precision bf16 still can.
PLANNER_KEEPS_FP32 = "the planner's small LSTMs train no faster in bf16 (docs/results.md)"

log = logging.getLogger("hp.planner")


class PlannerService:
    def __init__(self, config: PlannerServiceConfig):
        self.cfg = config
        self.prefix = keys.check_prefix(config.prefix)
        self.stop = threading.Event()
        self.train_wake = threading.Event()
        # Per task: its preset's settings, then --task-settings over them. ValueError names a bad spec.
        explicit = parse_task_settings(config.task_settings)
        self.task_settings = {
            task: {**config.task_presets.get(task, {}), **explicit.get(task, {})}
            for task in {*config.task_presets, *explicit}
        }
        self.catalog = TaskCatalog(config.planner, self.task_settings)
        self.book = TaskBook(config.max_tasks, config.max_unknown_tasks, self.catalog.declared)
        self.compute = resolve_compute(config.device, config.precision, auto_bf16=PLANNER_KEEPS_FP32)
        self.ingest = Ingest(
            self.book,
            self._settings,
            config.max_payload_bytes,
            config.max_queue,
            on_qualified=self.train_wake.set,
            on_gap=lambda task, wid: self.repair.request(task, wid),
            max_queue_bytes=config.max_queue_bytes,
            goal_dim_for=self.catalog.goal_dim,
            goals_source=self.catalog.source,
        )
        self.repair = Repair(
            self.prefix, self.book, self.ingest, config.repair_interval_s, config.max_payload_bytes, self.stop
        )
        self.checkpoints = Checkpoints(
            config.checkpoint_dir,
            self.book,
            self.ingest.lock,
            config.keep_snapshots,
            self._settings,
            self.catalog.goal_dim,
        )
        self.queries = Queries(
            self.prefix,
            self.book,
            config.max_payload_bytes,
            self.repair.live_workers,
            self.stop,
            config.max_pending_queries,
            config.max_query_wait_ms,
        )
        self.trainer = (
            TrainerProcess(self.book, config.num_threads, config.log_level, config.trainer_priority)
            if config.trainer == "process"
            else None
        )
        self.series: PlannerSeries | None = None
        if config.tensorboard and (config.tensorboard_dir or config.checkpoint_dir):
            self.series = PlannerSeries(Path(config.tensorboard_dir or Path(config.checkpoint_dir) / "tb"))
        elif config.tensorboard:
            log.warning(
                "no TensorBoard series: give --tensorboard-dir or --checkpoint-dir (--no-tensorboard: none wanted)"
            )
        self.session: zenoh.Session | None = None
        self._decl: list = []
        self._threads: list[threading.Thread] = []

    @property
    def tasks(self) -> dict[str, TaskState]:
        return self.book.tasks

    def _settings(
        self, task: str, goal_dim: int, distance_threshold: float | None = None, rotation_threshold: float | None = None
    ) -> PlannerSettings:
        s = self.catalog.settings(task, goal_dim, distance_threshold, rotation_threshold)
        s.precision, s.device = self.compute.precision, self.compute.device
        return s

    def on_episode(self, sample: zenoh.Sample) -> None:
        try:
            key = str(sample.key_expr)
            task = keys.parse_task(self.prefix, key)
            if task is not None and key != keys.episodes_key(self.prefix, task):
                task = None  # a put on a wildcard key that our subscription intersects: rejected (bad_key)
            self.ingest.submit_payload(task, sample.payload.to_bytes())
        except Exception as e:  # never let a callback raise
            log.exception("episode callback failed: %s", e)

    # ------------------------------------------------------------ training
    def _train_loop(self) -> None:
        while not self.stop.is_set():
            worked = False
            for ts in list(self.book.tasks.values()):
                p = ts.planner
                if p is None:
                    continue
                n = p.available_budget(TRAIN_CHUNK)
                for _ in range(n):
                    p.train_step()
                    p.spend_budget(1)
                worked = worked or n > 0
                if n == 0 and p.filled and p.model_version != p.train_steps:
                    p.publish()  # idle: let the inference copy catch up with the latest weights
                if n:
                    self._checkpoint_if_due(ts)  # here, between steps: the weights are not half updated
            if not worked:
                self.train_wake.wait(0.5)
                self.train_wake.clear()

    def _checkpoint_loop(self) -> None:
        """With a trainer process: its state comes from between two of its steps (TrainerProcess.fetch_state)."""
        while not self.stop.wait(0.5):
            for ts in list(self.book.tasks.values()):
                self._checkpoint_if_due(ts)

    def _checkpoint_if_due(self, ts: TaskState) -> None:
        p = ts.planner
        if p is not None and p.train_steps - ts.last_ckpt_step >= self.cfg.checkpoint_every:
            try:
                self.checkpoints.save(ts)
            except Exception as e:
                log.error("checkpoint of %s failed: %s", ts.task, e)

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        torch.set_num_threads(max(1, self.cfg.num_threads))
        self.checkpoints.restore()
        if self.trainer is not None:
            self.trainer.start()  # before the Zenoh session and the threads: see TrainerProcess.start
        self.session = self.repair.session = zenoh.open(
            make_zenoh_config(self.cfg.zenoh, self.cfg.prefix, self.cfg.max_payload_bytes)
        )
        s, p = self.session, self.prefix
        self._decl.append(s.declare_subscriber(keys.all_episodes_key(p), self.on_episode))
        self._decl.append(s.declare_queryable(keys.all_subgoals_key(p), self.queries.on_subgoal_query))
        self._decl.append(s.declare_queryable(keys.status_key(p), self.queries.on_status_query))
        self._decl.append(
            s.liveliness().declare_subscriber(keys.worker_presence_pattern(p), self.repair.on_presence, history=True)
        )
        loops = [
            ("ingest", self.ingest.run),
            ("queries", self.queries.run),
            ("repair", self.repair.run),
            ("checkpoint", self._checkpoint_loop) if self.trainer is not None else ("train", self._train_loop),
        ]
        for name, fn in loops:
            t = threading.Thread(target=fn, name=f"hp-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        log.info(
            "planner service up: mode %s, listen %s, connect %s, prefix %s, k %s, strategy %s, warm-up %d, "
            "training in %s, %s",
            self.cfg.zenoh.mode,
            listened_endpoints(self.cfg.zenoh) or "none",
            self.cfg.zenoh.connect,
            p,
            self.cfg.planner.k if self.cfg.planner.k is not None else "per task (2 for 7-D goals, else 4)",
            self.cfg.planner.strategy.value,
            self.cfg.planner.warmup_episodes,
            f"trainer process {self.trainer.pid}" if self.trainer is not None else "a thread",
            self.compute.describe(),
        )
        if self.series is not None:
            log.info("TensorBoard series in %s (tensorboard --logdir %s)", self.series.log_dir, self.series.log_dir)

    def status_line(self) -> str:
        return self.queries.status_line()

    def write_series(self) -> None:
        """One point of every task's TensorBoard series (run() calls it every --tensorboard-interval-s)."""
        if self.series is not None:
            try:
                self.series.write(self.book)
            except Exception as e:  # a full disk must not stop the planner
                log.error("could not write the TensorBoard series: %s", e)

    def shutdown(self) -> None:
        self.stop.set()
        self.train_wake.set()
        self.queries.wake()
        self.repair.wake.set()
        for d in self._decl:
            try:
                d.undeclare()
            except Exception:
                pass
        self._decl.clear()
        self.ingest.drain()
        self.ingest.stop()
        for t in self._threads:
            t.join(timeout=10)
        self._threads.clear()
        log.info("final " + self.status_line())  # after the ingest queue's last episode
        if self.series is not None:
            self.write_series()
            self.series.close()
        for ts in list(self.book.tasks.values()):
            try:
                self.checkpoints.save(ts)
            except Exception as e:
                log.error("final checkpoint of %s failed: %s", ts.task, e)
        if self.trainer is not None:
            self.trainer.stop()
        if self.session is not None:
            self.session.close()
            self.session = self.repair.session = None
        log.info("planner service stopped")

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.shutdown()


def run(config: PlannerServiceConfig, stop_event: threading.Event | None = None) -> None:
    """Run the service until ``stop_event`` is set (or forever)."""
    stop_event = stop_event or threading.Event()
    with PlannerService(config) as svc:
        last = last_trim = last_series = time.monotonic()
        while not stop_event.wait(0.2):
            svc.book.log_summary()
            if time.monotonic() - last_series >= config.tensorboard_interval_s:
                last_series = time.monotonic()
                svc.write_series()
            if time.monotonic() - last >= config.status_log_interval_s:
                last = time.monotonic()
                log.info(svc.status_line())
            if config.heap_trim_interval_s > 0 and time.monotonic() - last_trim >= config.heap_trim_interval_s:
                last_trim = time.monotonic()
                trim_heap()
                svc.queries.memory["heap_trims"] += 1
                svc.queries.memory["last_trim_ms"] = round(1e3 * (time.monotonic() - last_trim), 3)
        svc.book.log_summary(force=True)
        log.info(svc.status_line())
