"""One function from our connection settings to a ``zenoh.Config``."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import zenoh


@dataclass
class ZenohSettings:
    mode: str = "client"
    """Zenoh session mode: client, peer or router (router = this process is the Zenoh router)."""
    listen: list[str] = field(default_factory=list)
    """Endpoints to listen on, e.g. tcp/127.0.0.1:7447."""
    connect: list[str] = field(default_factory=list)
    """Endpoints to connect to, e.g. tcp/127.0.0.1:7447."""
    multicast_scouting: bool = False
    """Enable multicast scouting (off by default: explicit endpoints only)."""
    retry_connect: bool = False
    """Open even when no connect endpoint answers yet, and keep trying them forever (peer mode;
    a client-mode session cannot open without a router). Workers use this so that they can
    start before the planner and survive its restarts."""


def make_zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    if settings.mode not in ("client", "peer", "router"):
        raise ValueError(f"zenoh mode must be client, peer or router, got {settings.mode!r}")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(settings.mode))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(settings.multicast_scouting)))
    if settings.listen or settings.mode == "peer":
        # A peer otherwise listens on every interface on a random port; ours only dial out.
        cfg.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    if settings.connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    if settings.retry_connect:
        if settings.mode != "peer":
            raise ValueError("retry_connect needs mode peer: a client session cannot open without a router")
        cfg.insert_json5("connect/exit_on_failure", "false")
        cfg.insert_json5("connect/timeout_ms", "-1")
        # Zenoh's default backoff grows to 4 s between tries; a restarted planner should get
        # its workers back within about a second.
        cfg.insert_json5("connect/retry", json.dumps({"period_init_ms": 250, "period_max_ms": 1000,
                                                      "period_increase_factor": 2}))
    # A client whose router goes away keeps reconnecting (measured with zenoh 1.10.2); opening a client
    # session with no router reachable fails at once with zenoh.ZError.
    return cfg
