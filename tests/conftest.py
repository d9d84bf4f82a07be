"""Shared fixtures for the planner/protocol tests: free loopback ports and real Zenoh sessions."""

from __future__ import annotations

import time

import pytest
import torch

from launcher.hp_run import free_port  # noqa: F401  (one definition, shared with hp-run)

# The service runs torch single-threaded by default; do the same in tests (2-core machines).
torch.set_num_threads(1)


def wait_for(pred, timeout_s: float = 10.0, interval_s: float = 0.02) -> bool:
    """Poll ``pred`` until it is true or the timeout passes (behaviour, not timing, is asserted)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(interval_s)
    return bool(pred())


@pytest.fixture
def processes():
    """Every process a test starts (append it here) is killed at teardown, pass or fail."""
    import subprocess

    started: list[subprocess.Popen] = []
    yield started
    for p in started:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def client_session_factory():
    """Open client-mode Zenoh sessions to 127.0.0.1:port (multicast off); all closed at teardown."""
    import zenoh

    from protocol.zenoh_config import ZenohSettings, make_zenoh_config

    opened = []

    def _open(port: int):
        # A planner process started by the test listens once it has imported torch and warmed it up for its
        # trainer: seconds on a loaded 2-core machine, but more than 30 s once, with two training runs and the
        # live compose test beside the suite. The wait ends as soon as it listens.
        end = time.monotonic() + 120
        while True:
            try:
                s = zenoh.open(make_zenoh_config(ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"])))
                break
            except Exception:
                if time.monotonic() > end:
                    raise
                time.sleep(0.05)
        opened.append(s)
        return s

    yield _open
    for s in opened:
        try:
            s.close()
        except Exception:
            pass
