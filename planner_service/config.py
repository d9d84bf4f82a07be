"""The planner service's configuration (its field docstrings are the --help of hp-planner)."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Annotated

import tyro

from protocol.codec import DEFAULT_MAX_PAYLOAD_BYTES
from protocol.zenoh_config import ZenohSettings


class Strategy(str, enum.Enum):
    time = "time"
    route = "route"


def _router_settings() -> ZenohSettings:
    return ZenohSettings(mode="router", listen=["tcp/127.0.0.1:7447"])


@dataclass
class PlannerServiceConfig:
    zenoh: Annotated[ZenohSettings, tyro.conf.OmitArgPrefixes] = field(default_factory=_router_settings)
    """Zenoh session: by default this process is the router, listening on tcp/127.0.0.1:7447."""
    prefix: str = "hp"
    """Key-expression prefix shared by all processes of one system."""
    k: int = 4
    """Number of subgoals the planner learns and returns."""
    strategy: Strategy = Strategy.time
    """Hindsight waypoint strategy: time (equal time intervals) or route (equal path-length intervals)."""
    warmup_episodes: int = 500
    """Qualified episodes a task's planner needs before it answers with subgoals (the reference's 500)."""
    min_train_steps: int = 1
    """Train steps a task's planner needs (besides the warm-up episodes) before it answers."""
    updates_per_episode: int = 20
    """Planner updates per ingested qualified episode (the reference: 40 updates per 2 episodes)."""
    max_backlog: int = 20_000
    """Cap on pending planner updates: if ingestion outpaces training, training lags by at most this many."""
    batch_size: int = 128
    """Planner minibatch size."""
    lr: float = 1e-3
    """Adam learning rate."""
    hidden_size: int = 64
    """LSTM hidden size of encoder and decoder."""
    buffer_episodes: int = 10_000
    """Planner buffer size per task (a ring of episodes)."""
    reverse_decoding: bool = False
    """Decode subgoals nearest-to-destination first (the authors' code), then flip them."""
    rho_weighting: bool = False
    """Weight each episode's likelihood by rho = |end - start| / steps (Eq. 6), normalised to batch mean 1."""
    qualify_factor: float = 2.0
    """An episode qualifies when its achieved goal moves more than qualify_factor x distance_threshold."""
    distance_threshold: float = 0.05
    """The environment's success distance threshold delta (0.05 for Fetch)."""
    publish_every: int = 10
    """Train steps between refreshes of the inference copy of the weights (model_version = its train steps)."""
    checkpoint_dir: str | None = None
    """Directory for per-task checkpoints (restored at start); none = no checkpoints."""
    keep_snapshots: bool = False
    """Also keep every periodic checkpoint as <task>/snapshots/step-<N>.pt (for figures of the planner over training)."""
    checkpoint_every: int = 1000
    """Write a task's checkpoint every this many of its train steps (and always on shutdown)."""
    seed: int = 0
    """Random seed (torch and numpy)."""
    num_threads: int = 1
    """torch intra-op threads in this process."""
    log_level: str = "INFO"
    """Python logging level."""
    status_log_interval_s: float = 10.0
    """Seconds between status lines in the log."""
    max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES
    """Largest accepted message in bytes (checked before decoding; Zenoh itself drops oversized messages silently)."""
    max_queue: int = 200_000
    """Episodes waiting for ingestion before new ones are refused (code overloaded)."""
    repair_interval_s: float = 1.0
    """Seconds between replay sweeps that ask live workers for episodes the service has not seen."""
