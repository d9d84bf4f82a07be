"""Peak RSS (VmHWM) of a planner process that is sent one oversized put on an episodes key, with Zenoh's
receive limit from the default payload limit (1 MiB) and with a payload limit above the put's size (so the
put is reassembled and copied, then refused by our own check). docs/security.md, docs/results.md."""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np
import tyro
import zenoh

from launcher.hp_run import free_port
from protocol import keys
from protocol.client import PlannerClient
from protocol.zenoh_config import ZenohSettings, make_zenoh_config

TASK = "FetchPush-v4"


@dataclass
class BigPutConfig:
    put_mib: int = 64
    """Size of the oversized put in MiB."""
    wide_payload_mib: int = 200
    """The second run's --max-payload-bytes in MiB (above the put: Zenoh lets it through)."""


def peak_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))


def measure(put_mib: int, planner_flags: list[str]) -> tuple[float, dict]:
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "planner_service",
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--trainer",
            "thread",
            "--heap-trim-interval-s",
            "0",
            *planner_flags,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        end = time.monotonic() + 120
        while True:
            try:
                session = zenoh.open(make_zenoh_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"])))
                break
            except zenoh.ZError:
                if time.monotonic() > end:
                    raise
                time.sleep(0.1)
        with session:
            client = PlannerClient(session, TASK, worker_id="w0", timeout_s=1.0)
            rng = np.random.default_rng(0)

            def episode() -> None:
                start = rng.uniform(-1, 1, 3)
                client.publish_episode(np.linspace(start, start + 0.4, 21).astype(np.float32), np.ones(3), True)

            def received() -> int:
                st = client.status()
                return st["tasks"][TASK]["episodes_received"] if st and TASK in st["tasks"] else 0

            episode()
            while received() < 1:
                time.sleep(0.2)
            before = peak_kib(proc.pid)
            session.put(
                keys.episodes_key("hp", TASK), bytes(put_mib << 20), congestion_control=zenoh.CongestionControl.BLOCK
            )
            episode()
            while received() < 2:
                time.sleep(0.2)
            grown = (peak_kib(proc.pid) - before) / 1024
            rejected = client.status()["tasks"][TASK]["rejected"]
            client.close()
        return grown, rejected
    finally:
        proc.terminate()
        proc.wait(60)


def main() -> None:
    c = tyro.cli(BigPutConfig)
    for label, flags in (
        ("default (1 MiB payload limit)", []),
        (f"--max-payload-bytes {c.wide_payload_mib} MiB", ["--max-payload-bytes", str(c.wide_payload_mib << 20)]),
    ):
        grown, rejected = measure(c.put_mib, flags)
        print(f"{label}: {c.put_mib} MiB put -> planner peak RSS +{grown:.1f} MiB, rejected {rejected}", flush=True)


if __name__ == "__main__":
    main()
