"""Worker presence over Zenoh liveliness (a killed worker disappears, others carry on) and
a clean stop of the whole system on SIGTERM (every process checkpoints)."""

import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from agent_worker.metrics import read_metrics
from planner_service.service import PlannerService
from protocol.client import PlannerClient
from tests.conftest import free_port, wait_for
from tests.test_planner_service import TASK, service_config, traj

DOOMED_WORKER = textwrap.dedent("""
    import sys, time, zenoh, numpy as np
    from protocol.client import PlannerClient
    from protocol.zenoh_config import ZenohSettings, make_zenoh_config
    s = zenoh.open(make_zenoh_config(ZenohSettings(mode="client", connect=[sys.argv[1]])))
    c = PlannerClient(s, sys.argv[2], worker_id="doomed")
    c.publish_episode(np.linspace(0, 1, 21)[:, None].repeat(3, 1).astype(np.float32), np.ones(3), False)
    print("up", flush=True)
    time.sleep(600)
""")


@pytest.mark.timeout(120)
def test_killed_worker_disappears_and_harms_nobody(port, client_session_factory):
    with PlannerService(service_config(port)) as svc:
        doomed = subprocess.Popen(
            [sys.executable, "-c", DOOMED_WORKER, f"tcp/127.0.0.1:{port}", TASK], stdout=subprocess.PIPE, text=True
        )
        try:
            assert doomed.stdout.readline().strip() == "up"
            survivor = PlannerClient(client_session_factory(port), TASK, worker_id="survivor", timeout_s=1.0)
            rng = np.random.default_rng(0)
            for _ in range(12):
                survivor.publish_episode(traj(rng), np.ones(3), True)

            def live():
                return set((survivor.status() or {}).get("workers", []))

            assert wait_for(lambda: live() == {f"{TASK}/doomed", f"{TASK}/survivor"}, timeout_s=20)
            doomed.send_signal(signal.SIGKILL)
            doomed.wait()
            assert wait_for(lambda: live() == {f"{TASK}/survivor"}, timeout_s=30)
            # The survivor is unaffected: its episodes all arrived and it gets plans.
            assert wait_for(lambda: svc.tasks[TASK].stats()["episodes_received"] == 13, timeout_s=20)
            assert wait_for(lambda: survivor.plan(np.zeros(3), np.ones(3)) is not None, timeout_s=30)
            assert svc.tasks[TASK].stats()["missing"] == 0
        finally:
            doomed.kill()


@pytest.mark.timeout(300)
def test_sigterm_stops_the_whole_system_with_checkpoints(tmp_path):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "launcher",
            "--env",
            "FetchReach-v4",
            "--workers",
            "2",
            "--epochs",
            "50",
            "--cycles",
            "3",
            "--warmup-episodes",
            "4",
            "--port",
            str(free_port()),
            "--run-dir",
            str(tmp_path),
            "--worker-args=--updates 2 --batch-size 32 --hidden 32 --test-episodes 2",
            "--planner-args=--qualify-factor 0.5 --min-train-steps 20",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    metrics = [tmp_path / f"worker-{i}" / "metrics.jsonl" for i in range(2)]
    try:
        assert wait_for(lambda: all(len(read_metrics(m)) >= 1 for m in metrics), timeout_s=200)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert "stopping" in out
    for i in range(2):
        assert (tmp_path / f"worker-{i}" / "checkpoint" / "meta.json").is_file()
        assert len(read_metrics(metrics[i])) < 50
        assert "checkpoint written" in (tmp_path / f"worker-{i}" / "worker.log").read_text()
    assert (tmp_path / "planner" / "FetchReach-v4").is_dir()
    assert "planner service stopped" in (tmp_path / "planner" / "planner.log").read_text()
    assert (tmp_path / "learning_curves.png").is_file() and (tmp_path / "summary.json").is_file()
