"""The FetchReach learning tests: vanilla DDPG+HER solves FetchReach-v4 within 5 short epochs (10 cycles
each) with the reference hyperparameters, as a group of two (hp-run's default; kept in CI) and as a lone
worker (marked slow: a group of one is the lone worker step for step, tests/test_group.py, so CI's minute
is better spent on the group). Each stops at the first epoch that reaches 0.9: the epochs after it could
not change the verdict."""

import pytest

from agent_worker.config import WorkerConfig
from agent_worker.loop import Worker


@pytest.mark.slow
@pytest.mark.learning
@pytest.mark.timeout(900)
def test_fetchreach_reaches_90_percent_within_5_short_epochs(tmp_path):
    worker = Worker(
        WorkerConfig(
            env="FetchReach-v4", epochs=5, cycles=10, seed=0, run_dir=tmp_path, progress=False, tensorboard=False
        )
    )
    curve: list[float] = []
    while len(curve) < 5 and not (curve and curve[-1] >= 0.9):
        metrics = worker.train_epoch()
        assert metrics["episodes"] == 20 * (len(curve) + 1)  # 10 cycles x 2 rollouts per epoch
        curve.append(metrics["test_success"])
    assert max(curve) >= 0.9, f"test success per epoch: {curve}"


@pytest.mark.learning
@pytest.mark.timeout(900)
def test_a_group_of_two_reaches_90_percent_within_5_short_epochs(tmp_path):
    """Two hp-worker processes, one policy (hp-run's default group), the same 5 short epochs. The run is
    stopped (SIGTERM, as a user's Ctrl-C) once the group's test success reaches 0.9: the epochs after that
    could not change the verdict, and CI's time is better spent elsewhere."""
    import signal
    import subprocess
    import sys
    import time

    from agent_worker.metrics import read_metrics

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "launcher",
            "--env",
            "FetchReach-v4",
            "--workers",
            "2",
            "--planner",
            "off",
            "--epochs",
            "5",
            "--cycles",
            "10",
            "--run-dir",
            str(tmp_path),
            "--worker-args=--no-tensorboard",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    rows = lambda i: read_metrics(tmp_path / f"worker-{i}" / "metrics.jsonl")  # noqa: E731
    try:
        while proc.poll() is None and not any(r["group_test_success"] >= 0.9 for r in rows(0)):
            time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out[-3000:]
    curve = [r["group_test_success"] for r in rows(0)]
    assert 1 <= len(curve) <= 5 and [r["group_test_success"] for r in rows(1)][: len(curve)] == curve
    assert rows(0)[-1]["group_episodes"] == 2 * len(curve) * 10 * 2  # both members' episodes, 2 per cycle each
    assert max(curve) >= 0.9, f"group test success per epoch: {curve}"
    # In the precision and on the device hp-worker's --precision auto and --device auto pick on this machine.
    from agent_worker.loop import resolve_learner

    auto = resolve_learner(WorkerConfig())
    assert {(r["precision"], r["device"]) for i in (0, 1) for r in rows(i)} == {(auto.precision, auto.device)}
