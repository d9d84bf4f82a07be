"""Planner benchmark (not a test): subgoal-query latency/throughput over Zenoh on loopback against a bare
echo queryable hosted the same way (a separate router-mode process), and episode ingest rate while training.

    .venv/bin/python bench/bench_planner.py [--queries 3000] [--episodes 20000] [--window 32]

Writes a JSON summary to runs/planner.json (and prints it).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TASK = "FetchPush-v4"


@dataclass
class BenchConfig:
    queries: int = 3000
    """Sequential queries for the latency figures (after 200 warm-up queries)."""
    throughput_s: float = 3.0
    """Seconds of the closed-loop throughput run."""
    window: int = 32
    """Queries in flight at once during the throughput run."""
    episodes: int = 20000
    """Episodes published as fast as possible for the ingest figure."""
    train_steps: int = 300
    """Offline train steps of the model loaded into the planner."""
    out: str = "runs/planner.json"
    """Where to write the JSON summary."""
    role: str = "bench"
    """Internal: 'echo' runs the bare echo queryable."""
    port: int = 0
    """Internal: port for --role echo."""


def free_port() -> int:
    from launcher.hp_run import free_port as free  # imported when called: it brings torch, which clients do not need

    return free()


def echo_main(port: int) -> None:
    import zenoh

    from protocol.zenoh_config import ZenohSettings, make_zenoh_config

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    with zenoh.open(make_zenoh_config(ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"]))) as s:

        def cb(q):
            q.reply(q.key_expr, q.payload.to_bytes() if q.payload is not None else b"")

        qa = s.declare_queryable("hp/*/subgoals", cb)
        print("echo ready", flush=True)
        stop.wait()
        qa.undeclare()


def fake_episode(rng, T=50):
    start = rng.uniform([1.1, 0.5, 0.42], [1.5, 1.0, 0.42])
    corner = start + rng.uniform(-0.1, 0.1, 3) * [1, 1, 0]
    end = corner + rng.uniform(-0.15, 0.15, 3) * [1, 1, 0]
    t = np.linspace(0, 1, T + 1)[:, None]
    path = np.where(t < 0.5, start + (corner - start) * 2 * t, corner + (end - corner) * (2 * t - 1))
    return path.astype(np.float32)


def make_checkpoint(root: str, steps: int) -> None:
    import torch

    torch.set_num_threads(1)
    from planner_service import checkpoint as ckpt
    from planner_service.planner import PlannerSettings, TaskPlanner
    from planner_service.seqtrack import SeqTracker

    p = TaskPlanner(PlannerSettings(goal_dim=3, k=4, warmup_episodes=1, min_train_steps=1))
    rng = np.random.default_rng(0)
    n = 0
    while n < 600:
        n += p.ingest(fake_episode(rng))
    for _ in range(steps):
        p.train_step()
    p.budget = 0  # the latency runs measure an idle-trained planner; the ingest run trains as episodes arrive
    ckpt.save(
        root,
        TASK,
        {
            "planner": p.state_dict(),
            "tracker": SeqTracker().state(),
            "received": n,
            "duplicates": 0,
            "rejected": {},
            "task": TASK,
        },
    )


def wait_listening(port: int, timeout=60.0):
    import socket

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"nothing listens on {port}")


def latency_and_throughput(session, payload: bytes, cfg: BenchConfig, check) -> dict:
    import zenoh

    key = f"hp/{TASK}/subgoals"
    for _ in range(200):
        for r in session.get(key, payload=payload, timeout=2.0):
            check(r)
    lat = []
    for _ in range(cfg.queries):
        t0 = time.perf_counter()
        n = 0
        for r in session.get(key, payload=payload, timeout=2.0):
            check(r)
            n += 1
        lat.append(time.perf_counter() - t0)
        assert n == 1
    lat_ms = np.array(lat) * 1e3
    # closed loop with a window of in-flight queries
    sem = threading.Semaphore(cfg.window)
    done = [0]
    errors = [0]
    lock = threading.Lock()

    def on_reply(r):
        if r.ok is None:
            with lock:
                errors[0] += 1

    def on_drop():
        with lock:
            done[0] += 1
        sem.release()

    t_end = time.perf_counter() + cfg.throughput_s
    t0 = time.perf_counter()
    issued = 0
    while time.perf_counter() < t_end:
        sem.acquire()
        session.get(key, zenoh.handlers.Callback(on_reply, on_drop), payload=payload, timeout=2.0)
        issued += 1
    for _ in range(cfg.window):
        sem.acquire()
    elapsed = time.perf_counter() - t0
    return {
        "p50_ms": float(np.percentile(lat_ms, 50)),
        "p99_ms": float(np.percentile(lat_ms, 99)),
        "mean_ms": float(lat_ms.mean()),
        "max_ms": float(lat_ms.max()),
        "n": len(lat),
        "throughput_qps": done[0] / elapsed,
        "window": cfg.window,
        "throughput_errors": errors[0],
    }


def main(cfg: BenchConfig) -> dict:
    import zenoh

    from protocol import codec
    from protocol import messages as m
    from protocol.client import PlannerClient
    from protocol.zenoh_config import ZenohSettings, make_zenoh_config

    env = dict(os.environ, PYTHONPATH=str(ROOT))
    result: dict = {"machine": os.uname().nodename, "cpus": os.cpu_count(), "loadavg_start": os.getloadavg()}
    req = codec.encode(m.SubgoalRequest(TASK, np.array([1.3, 0.75, 0.42]), np.array([1.4, 0.9, 0.42])))

    # ---- echo
    ep = free_port()
    echo = subprocess.Popen([sys.executable, __file__, "--role", "echo", "--port", str(ep)], env=env)
    try:
        wait_listening(ep)
        with zenoh.open(make_zenoh_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{ep}"]))) as s:
            time.sleep(0.5)
            result["echo"] = latency_and_throughput(s, req, cfg, lambda r: r.ok)
    finally:
        echo.send_signal(signal.SIGTERM)
        echo.wait(10)
    print("echo", json.dumps(result["echo"]), flush=True)

    # ---- planner with a trained model
    with tempfile.TemporaryDirectory() as ck:
        make_checkpoint(ck, cfg.train_steps)
        pp = free_port()
        planner = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "planner_service",
                "--listen",
                f"tcp/127.0.0.1:{pp}",
                "--checkpoint-dir",
                ck,
                "--warmup-episodes",
                "1",
                "--min-train-steps",
                "1",
                "--log-level",
                "WARNING",
                "--max-backlog",
                "20000",
            ],
            env=env,
            cwd=str(ROOT),
        )
        try:
            wait_listening(pp)
            with zenoh.open(make_zenoh_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{pp}"]))) as s:
                time.sleep(0.5)

                def check(r):
                    rep = codec.decode_reply(r.ok.payload.to_bytes())
                    assert rep.ready and rep.subgoals.shape == (4, 3), rep

                result["planner"] = latency_and_throughput(s, req, cfg, check)
                print("planner", json.dumps(result["planner"]), flush=True)
                client = PlannerClient(s, TASK, timeout_s=1.0)
                lat = []
                for _ in range(500):
                    t0 = time.perf_counter()
                    assert client.plan(np.array([1.3, 0.75, 0.42]), np.array([1.4, 0.9, 0.42])) is not None
                    lat.append(time.perf_counter() - t0)
                result["planner_client_plan_p50_ms"] = float(np.percentile(lat, 50) * 1e3)

                # ---- ingest while training
                w = PlannerClient(s, TASK, worker_id="bench", timeout_s=1.0)
                rng = np.random.default_rng(1)
                eps = [fake_episode(rng) for _ in range(500)]
                base = client.status()["tasks"][TASK]["episodes_received"]
                time.sleep(1.5)  # let the planner see the worker's token first
                t0 = time.perf_counter()
                for i in range(cfg.episodes):
                    a = eps[i % len(eps)]
                    w.publish_episode(a, a[-1], False)
                t_pub = time.perf_counter() - t0
                final = None
                while time.perf_counter() - t0 < 120:
                    st = client.status()["tasks"][TASK]
                    if st["episodes_received"] - base >= cfg.episodes:
                        final = st
                        break
                    time.sleep(0.01)
                t_all = time.perf_counter() - t0
                st = client.status()["tasks"][TASK]
                result["ingest"] = {
                    "episodes": cfg.episodes,
                    "publish_s": t_pub,
                    "all_ingested_s": t_all,
                    "episodes_per_s": cfg.episodes / t_all if final else None,
                    "ingested": st["episodes_received"] - base,
                    "missing": st["missing"],
                    "duplicates": st["duplicates"],
                    "rejected": st["rejected_total"],
                    "train_steps_at_end": st["train_steps"],
                    "pending_updates": st["pending_updates"],
                    "T": 50,
                    "payload_bytes": len(codec.encode(m.EpisodeMsg(TASK, "bench", 0, eps[0], eps[0][-1], False, 50))),
                }
                w.close()
                client.close()
        finally:
            planner.send_signal(signal.SIGTERM)
            result["planner_exit_code"] = planner.wait(60)
    e, p = result["echo"], result["planner"]
    result["loadavg_end"] = os.getloadavg()
    result["targets"] = {
        "p50_le_1.5x_echo": p["p50_ms"] <= 1.5 * e["p50_ms"],
        "p99_le_2ms": p["p99_ms"] <= 2.0,
        "ge_2000_qps": p["throughput_qps"] >= 2000,
        "ge_5000_eps_none_lost": bool(
            result["ingest"]["episodes_per_s"]
            and result["ingest"]["episodes_per_s"] >= 5000
            and result["ingest"]["ingested"] == cfg.episodes
        ),
    }
    out = ROOT / cfg.out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    c = tyro.cli(BenchConfig)
    if c.role == "echo":
        echo_main(c.port)
    else:
        main(c)
