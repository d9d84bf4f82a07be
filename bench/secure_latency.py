"""Query latency of the planner on the plain fabric and on the secure one (mutual TLS, user/password,
access control), same process, same machine, one after the other. Prints one markdown row per mode.

    python bench/secure_latency.py --queries 2000
"""

from __future__ import annotations

import socket
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from launcher.certs import make_run_pki  # noqa: E402
from planner_service.config import PlannerServiceConfig  # noqa: E402
from planner_service.planner import PlannerHyperParams  # noqa: E402
from planner_service.service import PlannerService  # noqa: E402
from protocol.client import PlannerClient  # noqa: E402
from protocol.zenoh_config import FabricSecurity, ZenohSettings, make_zenoh_config  # noqa: E402


@dataclass
class Args:
    queries: int = 2000
    """Sequential subgoal queries timed per mode (after 200 warm-up)."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def settings(secure: bool, pki_dir: Path) -> tuple[ZenohSettings, ZenohSettings]:
    port = free_port()
    if not secure:
        return (
            ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"]),
            ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"]),
        )
    pki = make_run_pki(pki_dir, clients=("bench",))
    p, w = pki.identities["planner"], pki.identities["bench"]
    return (
        ZenohSettings(
            mode="router",
            listen=[f"tls/localhost:{port}"],
            security=FabricSecurity(
                tls_ca=pki.ca,
                tls_cert=p.cert,
                tls_key=p.key,
                users_file=pki.users_file,
                access_control=True,
                worker_identities=["bench"],
            ),
        ),
        ZenohSettings(
            mode="client",
            connect=[f"tls/localhost:{port}"],
            security=FabricSecurity(
                tls_ca=pki.ca, tls_cert=w.cert, tls_key=w.key, user=w.name, password_file=w.password_file
            ),
        ),
    )


def measure(secure: bool, n: int) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as tmp:
        router, client = settings(secure, Path(tmp) / "pki")
        cfg = PlannerServiceConfig(
            zenoh=router,
            planner=PlannerHyperParams(warmup_episodes=5, min_train_steps=1, updates_per_episode=2, batch_size=8),
        )
        rng = np.random.default_rng(0)
        with PlannerService(cfg) as svc, zenoh.open(make_zenoh_config(client)) as s:
            c = PlannerClient(s, "FetchPush-v4", worker_id="bench", timeout_s=1.0)
            for _ in range(5):
                start = rng.uniform(-1, 1, 3)
                c.publish_episode(np.linspace(start, start + 0.4, 51).astype(np.float32), np.ones(3), True)
            deadline = time.monotonic() + 30
            while not (svc.tasks.get("FetchPush-v4") and svc.tasks["FetchPush-v4"].stats()["ready"]):
                if time.monotonic() > deadline:
                    raise RuntimeError("the planner never became ready")
                time.sleep(0.05)
            times = []
            for i in range(200 + n):
                t = time.perf_counter()
                plan = c.plan(np.zeros(3), np.ones(3))
                if i >= 200:
                    times.append(time.perf_counter() - t)
                assert plan is not None
            c.close()
        return float(np.percentile(times, 50) * 1e3), float(np.percentile(times, 99) * 1e3)


def main(args: Args) -> None:
    print("| fabric | queries | p50 | p99 |\n| --- | --- | --- | --- |")
    for secure in (False, True, False, True):  # interleaved, so a change in the machine's load shows
        p50, p99 = measure(secure, args.queries)
        print(
            f"| {'secure (mTLS + password + ACL)' if secure else 'plain TCP'} | {args.queries} | {p50:.3f} ms | {p99:.3f} ms |"
        )


if __name__ == "__main__":
    main(tyro.cli(Args))
