"""hp-query: ask a running planner for subgoals (or its status) from the command line."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
import tyro
import zenoh

from protocol.client import PlannerClient
from protocol.zenoh_config import FabricSecurity, ZenohSettings, make_zenoh_config


@dataclass
class QueryConfig:
    task: str = "FetchPush-v4"
    """Task (gymnasium env id) to ask about."""
    start: list[float] = field(default_factory=list)
    """Start (achieved) goal, e.g. --start 1.3 0.7 0.42."""
    goal: list[float] = field(default_factory=list)
    """Final (desired) goal, same size as --start."""
    k: int | None = None
    """Number of subgoals (default: the planner's)."""
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    """Zenoh endpoints to connect to."""
    mode: str = "client"
    """Zenoh session mode."""
    prefix: str = "hp"
    """Key-expression prefix."""
    timeout_s: float = 1.0
    """Deadline for the reply in seconds."""
    status: bool = False
    """Print the planner's status as JSON instead of asking for subgoals."""
    security: Annotated[FabricSecurity, tyro.conf.OmitArgPrefixes] = field(default_factory=FabricSecurity)
    """On a secure fabric: --tls-ca/--tls-cert/--tls-key, --user and --password-file of a controller identity
    (e.g. compose's hp-query: it may ask for subgoals and status; docs/security.md)."""


def main_config(config: QueryConfig) -> int:
    settings = ZenohSettings(mode=config.mode, connect=list(config.connect), security=config.security)
    try:
        session = zenoh.open(make_zenoh_config(settings))
    except Exception as e:  # zenoh.ZError: no router at the endpoints
        print(f"cannot connect to {', '.join(config.connect)}: {e}", file=sys.stderr)
        return 1
    with session:
        with PlannerClient(session, config.task, prefix=config.prefix, timeout_s=config.timeout_s) as client:
            if config.status:
                st = client.status(timeout_s=config.timeout_s)
                if st is None:
                    print("no status reply (is the planner running?)", file=sys.stderr)
                    return 1
                print(json.dumps(st, indent=2, sort_keys=True))
                return 0
            if not config.start or len(config.start) != len(config.goal):
                print("--start and --goal are required and must have the same size", file=sys.stderr)
                return 2
            plan = client.plan(np.array(config.start, np.float32), np.array(config.goal, np.float32), k=config.k)
            if plan is None:
                c = {k: v for k, v in client.counters.items() if v}
                why = next(iter(c), "no_reply")
                msg = f"no plan: {why}"
                if client.last_error is not None:
                    msg += f" ({client.last_error.code}: {client.last_error.message})"
                print(msg, file=sys.stderr)
                return 1
            print(f"model_version {plan.model_version} train_steps {plan.train_steps}")
            for i, sg in enumerate(plan.subgoals):
                print(f"subgoal {i + 1}: " + " ".join(f"{x:.4f}" for x in sg))
            return 0


def main() -> None:
    sys.exit(main_config(tyro.cli(QueryConfig)))


if __name__ == "__main__":
    main()
