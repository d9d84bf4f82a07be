"""The planner service's configuration (its field docstrings are the --help of hp-planner)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

import tyro

from hp_common.accel import Device, Precision
from planner_service.planner import PlannerHyperParams
from protocol.codec import DEFAULT_MAX_PAYLOAD_BYTES
from protocol.zenoh_config import ZenohSettings


def _router_settings() -> ZenohSettings:
    return ZenohSettings(mode="router", listen=["tcp/127.0.0.1:7447"])


@dataclass
class PlannerServiceConfig:
    zenoh: Annotated[ZenohSettings, tyro.conf.OmitArgPrefixes] = field(default_factory=_router_settings)
    """Zenoh session: by default this process is the router, listening on tcp/127.0.0.1:7447."""
    prefix: str = "hp"
    """Key-expression prefix shared by all processes of one system."""
    planner: Annotated[PlannerHyperParams, tyro.conf.OmitArgPrefixes] = field(default_factory=PlannerHyperParams)
    """Every task's planner: model, waypoints, warm-up and training."""
    task_settings: list[str] = field(default_factory=list)
    """Per-task settings over the ones above, TASK:field=value[,field=value...], one per task, e.g.
    HandManipulateBlockRotateZ-v1:k=2,warmup_episodes=100. Fields: k, strategy, warmup_episodes,
    min_train_steps, updates_per_episode, qualify_factor, distance_threshold, rotation_threshold (the last
    two win over what the task's workers declare)."""
    checkpoint_dir: str | None = None
    """Directory for per-task checkpoints (restored at start); none = no checkpoints."""
    keep_snapshots: bool = False
    """Also keep every periodic checkpoint as <task>/snapshots/step-<N>.pt (for figures of the planner over training)."""
    checkpoint_every: int = 1000
    """Write a task's checkpoint every this many of its train steps (and always on shutdown)."""
    trainer: Literal["process", "thread"] = "process"
    """Where the planners train: a child process of the service (queries and ingest never wait for training,
    and training gets a core of its own), or a thread of this process (one interpreter for everything)."""
    trainer_priority: Literal["idle", "normal"] = "idle"
    """The trainer process's CPU priority. idle (Linux SCHED_IDLE): it trains on CPU time nothing else wants, so
    queries, ingest and the workers on the same machine never wait for it, and it takes every idle core; on a
    machine the workers keep busy it trains less (status says how much: training.updates_per_episode_made).
    normal: it competes like any process."""
    precision: Precision = Precision.AUTO
    """The trainer's arithmetic: bf16 (autocast matmuls; weights, Adam and the loss stay fp32) or fp32. auto: fp32
    (the planner's small LSTMs gain nothing from bf16); bf16 is refused on a CPU that would emulate it."""
    device: Device = Device.AUTO
    """Where the planners train: cpu or cuda; auto: cuda where torch sees a GPU. Queries are answered on the CPU."""
    num_threads: int = 1
    """torch intra-op threads in this process (and in the trainer process)."""
    log_level: str = "INFO"
    """Python logging level."""
    status_log_interval_s: float = 10.0
    """Seconds between status lines in the log."""
    heap_trim_interval_s: float = 30.0
    """Seconds between handing the heap's freed memory back to the OS (glibc malloc_trim; 0: never). Payloads of
    very different sizes leave the allocator holding freed memory, which otherwise shows as RSS growth."""
    max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES
    """Largest accepted message in bytes (checked before decoding; Zenoh itself drops oversized messages silently)."""
    max_queue: int = 200_000
    """Episodes waiting for ingestion before new ones are refused (code overloaded)."""
    max_queue_bytes: int = 256 * 2**20
    """Bytes of achieved goals waiting for ingestion before new episodes are refused (code overloaded): the
    queue is bounded in memory too, whatever the episodes' size."""
    max_pending_queries: int = 2048
    """Subgoal queries waiting for the query thread before new ones are refused at once (code overloaded)."""
    max_query_wait_ms: float = 25.0
    """A subgoal query that waited longer than half the deadline its request states (`deadline_ms`), or than this
    if it states none, in the planner's queue is refused (code overloaded) instead of answered late: 25 ms is
    half the worker's 50 ms deadline."""
    max_tasks: int = 64
    """Tasks this planner serves at most; episodes of a further task are refused (code too_many_tasks)."""
    repair_interval_s: float = 1.0
    """Seconds between replay sweeps that ask live workers for episodes the service has not seen."""
