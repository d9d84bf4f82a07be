"""hp-router: a Zenoh router and nothing else, for the hosts that do not run the planner.

One per host in a multi-host deployment (docs/multi-host.md): the host's workers are sessions of their own
host's router (which can listen on loopback only), and the router meshes with the planner's host by
connecting to it. zenohd does the same job (compose runs it); this one is the eclipse-zenoh wheel our
processes already use, configured from the same settings (TLS, passwords, access control) as they are."""

from __future__ import annotations

import logging
import signal
import threading
from dataclasses import dataclass, field
from typing import Annotated

import tyro
import zenoh

from protocol import keys
from protocol.zenoh_config import ZenohSettings, make_zenoh_config


def _router_settings() -> ZenohSettings:
    return ZenohSettings(mode="router", listen=["tcp/127.0.0.1:7447"])


@dataclass
class RouterConfig:
    zenoh: Annotated[ZenohSettings, tyro.conf.OmitArgPrefixes] = field(default_factory=_router_settings)
    """Listen endpoints for this host's sessions, connect endpoints of the routers to mesh with (kept retried:
    a router whose peer router is down or cut off reconnects when it is back)."""
    prefix: str = keys.DEFAULT_PREFIX
    """Key-expression prefix the access control (if on) guards."""


def run(config: RouterConfig, stop: threading.Event) -> None:
    if config.zenoh.mode != "router":
        raise SystemExit(f"hp-router: --mode must be router, got {config.zenoh.mode!r}")
    log = logging.getLogger("hp.router")
    with zenoh.open(make_zenoh_config(config.zenoh, config.prefix)) as session:
        log.info(
            "router %s listening on %s, meshing with %s",
            session.zid(),
            config.zenoh.listen or "nothing",
            config.zenoh.connect or "nobody",
        )
        stop.wait()
    log.info("router stopped")


def main() -> None:
    config = tyro.cli(RouterConfig, prog="hp-router", description="A Zenoh router (one per host) from HP's settings.")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: stop.set())
    run(config, stop)


if __name__ == "__main__":
    main()
