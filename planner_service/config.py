"""The planner service's configuration (its field docstrings are the --help of hp-planner: what a flag does; what was
measured is in docs/results.md)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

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
    """Per-task settings over the others and the task's preset, TASK:field=value[,...] (fields: goal_dim, k, strategy,
    warmup_episodes, min_train_steps, updates_per_episode, qualify_factor, distance/rotation_threshold)."""
    checkpoint_dir: str | None = None
    """Directory for per-task checkpoints (restored at start); none = no checkpoints."""
    keep_snapshots: bool = False
    """Also keep every periodic checkpoint as <task>/snapshots/step-<N>.pt (for figures of the planner over training)."""
    tensorboard: bool = True
    """Write each task's series for TensorBoard while the service runs (loss, qualified episodes, buffer fill,
    train steps/s, updates per episode made and dropped, lag, queries by outcome) to <tensorboard-dir>/<task>."""
    tensorboard_dir: str | None = None
    """Where the TensorBoard series go (default <checkpoint-dir>/tb; with neither, none are written and the log says so)."""
    tensorboard_interval_s: float = 5.0
    """Seconds between two points of the TensorBoard series."""
    checkpoint_every: int = 1000
    """Write a task's checkpoint every this many of its train steps (and always on shutdown)."""
    trainer: Literal["process", "thread"] = "process"
    """Where the planners train: a child process of the service (queries and ingest never wait for training,
    and training gets a core of its own), or a thread of this process (one interpreter for everything)."""
    trainer_priority: Literal["idle", "normal"] = "idle"
    """The trainer process's CPU priority: idle (Linux SCHED_IDLE, only CPU time nothing else wants) or normal
    (competes like any process; hp-run and compose pass it, their workers share the machine)."""
    precision: Precision = Precision.AUTO
    """The trainer's arithmetic: bf16 (autocast matmuls; weights, Adam and the loss stay fp32) or fp32; auto: fp32
    (docs/hardware.md). bf16 is refused on a CPU that would emulate it."""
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
    """Largest accepted message in bytes: Zenoh drops a longer one as it arrives (its receive limit, set from this),
    and the payload is checked again before decoding."""
    max_queue: int = 200_000
    """Episodes waiting for ingestion before new ones are refused (code overloaded)."""
    max_queue_bytes: int = 256 * 2**20
    """Bytes of achieved goals waiting for ingestion before new episodes are refused (code overloaded): the
    queue is bounded in memory too, whatever the episodes' size."""
    max_pending_queries: int = 2048
    """Subgoal queries waiting for the query thread before new ones are refused at once (code overloaded)."""
    max_query_wait_ms: float = 25.0
    """A query queued longer than half its `deadline_ms`, or than this if it states none, is refused (code
    overloaded) instead of answered late (25 ms: half the worker's 50 ms)."""
    max_tasks: int = 64
    """Tasks this planner serves at most; episodes of a further task are refused (code too_many_tasks)."""
    max_unknown_tasks: int = 4
    """Of those, tasks neither in the known-env table nor in --task-settings (their goals are what their first
    episode says); episodes of a further one are refused (code too_many_tasks)."""
    repair_interval_s: float = 1.0
    """Seconds between replay sweeps that ask live workers for episodes the service has not seen."""

    # --- where the settings come from (docs/presets.md) ------------------------------------
    config: Path | None = None
    """TOML file whose [planner] table overrides the built-in defaults (flags override it)."""
    print_config: bool = False
    """Print every resolved setting with its source, and each task's preset, and exit."""
    override: bool = False
    """Start from a checkpoint dir whose recorded training-shaping settings differ from these."""
    task_presets: Annotated[dict[str, dict[str, Any]], tyro.conf.Suppress] = field(default_factory=dict)
    """Per task: its preset's planner settings (presets/*.toml) that no file or flag set (filled by the CLI)."""
