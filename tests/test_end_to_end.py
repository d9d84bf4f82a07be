"""The HP system end to end on 127.0.0.1: the planner (as the Zenoh router) and two agent
workers on FetchReach-v4, as separate processes. Every published episode is counted by the
planner, workers get plans after the warm-up, killing the planner leaves the workers
training, and after its restart plans resume and no episode is missing."""

import json
import signal
import subprocess
import time

import pytest
import zenoh

from agent_worker.metrics import read_metrics
from launcher.hp_run import parse_args, planner_command, wait_for_port, worker_command
from protocol.client import PlannerClient
from protocol.zenoh_config import ZenohSettings, make_zenoh_config
from tests.conftest import free_port, wait_for

TASK = "FetchReach-v4"
EPOCHS = 1000  # never reached: the test stops the workers itself


def start(cmd, log_path, processes):
    proc = subprocess.Popen(cmd, stdout=open(log_path, "a"), stderr=subprocess.STDOUT)
    processes.append(proc)
    return proc


@pytest.mark.timeout(600)
def test_planner_and_two_workers_survive_a_planner_kill(tmp_path, processes):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = parse_args(
        [
            "--env",
            TASK,
            "--workers",
            "2",
            "--epochs",
            str(EPOCHS),
            "--cycles",
            "4",
            "--warmup-episodes",
            "6",
            "--port",
            str(port),
            "--run-dir",
            str(tmp_path),
            "--worker-args=--updates 4 --batch-size 64 --hidden 64 --test-episodes 2",
            "--planner-args=--qualify-factor 0.5 --updates-per-episode 4 --checkpoint-every 1000000 "
            "--min-train-steps 20",
        ]
    )
    (tmp_path / "planner").mkdir()
    planner = start(planner_command(cfg, endpoint, tmp_path), tmp_path / "planner" / "planner.log", processes)
    wait_for_port(port, 60, planner)
    workers = []
    rendezvous = free_port()  # the two workers are one training group, as hp-run starts them
    for i in range(2):
        (tmp_path / f"worker-{i}").mkdir()
        workers.append(
            start(
                worker_command(cfg, i, endpoint, tmp_path, rendezvous),
                tmp_path / f"worker-{i}" / "stdout.log",
                processes,
            )
        )
    metrics = [tmp_path / f"worker-{i}" / "metrics.jsonl" for i in range(2)]

    # The test's own session rides out the planner's restart like a worker does.
    settings = ZenohSettings(mode="peer", connect=[endpoint], retry_connect=True)
    with zenoh.open(make_zenoh_config(settings)) as session:
        client = PlannerClient(session, TASK, timeout_s=1.0)

        def task_status():
            st = client.status(timeout_s=1.0) or {}
            return st.get("tasks", {}).get(TASK, {}), st.get("workers", [])

        # Phase 1: the planner warms up, both workers are seen live, and both act on plans.
        assert wait_for(lambda: task_status()[0].get("ready") and len(task_status()[1]) == 2, timeout_s=180)
        assert wait_for(lambda: all(any(r["plan_share"] > 0 for r in read_metrics(m)) for m in metrics), timeout_s=180)
        # Phase 2: kill it hard (no checkpoint written: --checkpoint-every is huge).
        planner.send_signal(signal.SIGKILL)
        planner.wait()
        killed_at = time.time()
        epochs_at_kill = [len(read_metrics(m)) for m in metrics]
        # The workers keep training on g alone: each finishes an epoch with the planner down.
        assert wait_for(lambda: all(len(read_metrics(m)) > n for m, n in zip(metrics, epochs_at_kill)), timeout_s=180)
        assert all(w.poll() is None for w in workers)
        down = [r for m in metrics for r in read_metrics(m) if r["time"] > killed_at]
        assert down and all(r["episodes_published"] > 0 for r in down)
        # Phase 3: restart; it has no checkpoint, so everything must come back from the workers.
        planner = start(planner_command(cfg, endpoint, tmp_path), tmp_path / "planner" / "planner.log", processes)
        restarted_at = time.time()
        # Plans resume: each worker finishes an epoch after the restart in which it used plans.
        assert wait_for(
            lambda: all(
                any(r["time"] > restarted_at and r["plan_share"] > 0 for r in read_metrics(m)) for m in metrics
            ),
            timeout_s=240,
        ), [read_metrics(m)[-1] for m in metrics]
        # Stop the workers the way hp-run does: SIGTERM, they finish the cycle and checkpoint.
        for w in workers:
            w.send_signal(signal.SIGTERM)
        for w in workers:
            assert w.wait(timeout=120) == 0
        metas = [json.loads((tmp_path / f"worker-{i}" / "checkpoint" / "meta.json").read_text()) for i in range(2)]
        assert all(meta["published"] == meta["episodes"] > 0 for meta in metas)  # every episode was published
        published = sum(meta["published"] for meta in metas)
        # Every episode reached the planner exactly once, none missing.
        assert wait_for(lambda: task_status()[0].get("episodes_received") == published, timeout_s=60), task_status()
        stats, live = task_status()
        assert stats["missing"] == 0 and stats["rejected_total"] == 0
        assert wait_for(lambda: task_status()[1] == [], timeout_s=30)  # the workers' liveliness tokens are gone
    planner.send_signal(signal.SIGTERM)
    assert planner.wait(timeout=60) == 0
    assert (tmp_path / "planner" / TASK).is_dir()  # shutdown wrote the checkpoint
