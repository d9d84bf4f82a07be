"""TensorBoard while a run goes: the workers' per-epoch scalars and the planner's own series, read back with
TensorBoard's own reader; --tensorboard without the package is an error, not silence."""

from __future__ import annotations

import dataclasses
import logging
import sys
import threading

import numpy as np
import pytest
from conftest import wait_for
from trained_checkpoints import TASK, planner_config, reach_episode

pytestmark = pytest.mark.timeout(300)


def scalars(log_dir) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_the_workers_epochs_are_in_tensorboard_as_each_ends(tmp_path):
    from agent_worker.__main__ import run
    from agent_worker.config import WorkerConfig
    from agent_worker.ddpg import DDPGHyperParams
    from agent_worker.metrics import MetricsWriter, read_metrics

    # A point is readable as soon as its epoch is written, before the writer closes (the run goes on).
    (tmp_path / "live").mkdir()
    writer = MetricsWriter(tmp_path / "live", tensorboard=True)
    writer.write({"epoch": 0, "episodes": 100, "test_success": 0.25, "note": "not a number", "planned": True})
    assert scalars(tmp_path / "live" / "tb") == {
        "epoch": [(100, 0.0)],
        "episodes": [(100, 100.0)],
        "test_success": [(100, 0.25)],
    }
    writer.close()
    run_dir = tmp_path / "run"
    run(
        WorkerConfig(
            env=TASK,
            epochs=2,
            cycles=1,
            updates=2,
            batch_size=16,
            test_episodes=1,
            progress=False,
            ddpg=DDPGHyperParams(hidden=8),
            buffer_size=2000,
            run_dir=run_dir,
        )
    )
    rows = read_metrics(run_dir / "metrics.jsonl")
    got = scalars(run_dir / "tb")
    for key in ("test_success", "train_success", "critic_loss", "actor_loss", "q_mean", "env_steps_per_s"):
        assert got[key] == [(r["episodes"], pytest.approx(r[key])) for r in rows], key


def test_tensorboard_asked_for_without_the_package_is_a_clear_error(tmp_path, monkeypatch, capsys):
    from agent_worker.__main__ import main
    from agent_worker.metrics import MetricsWriter, TensorBoardMissing

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails as if not installed
    with pytest.raises(TensorBoardMissing, match="--no-tensorboard"):
        MetricsWriter(tmp_path, tensorboard=True)
    MetricsWriter(tmp_path, tensorboard=False).close()  # not asked for: fine
    with pytest.raises(SystemExit) as exit_info:
        main(
            [
                "--env",
                TASK,
                "--epochs",
                "1",
                "--cycles",
                "1",
                "--hidden",
                "8",
                "--no-progress",
                "--run-dir",
                str(tmp_path / "run"),
            ]
        )
    assert exit_info.value.code == 2
    assert "hp-worker: --tensorboard: the tensorboard package does not import" in capsys.readouterr().err
    for handler in logging.root.handlers[:]:  # the worker's, on this test's captured stderr
        logging.root.removeHandler(handler)
        handler.close()


def test_the_planners_series_are_in_tensorboard_while_it_runs(port, client_session_factory, tmp_path):
    from planner_service.service import run
    from protocol.client import PlannerClient

    config = dataclasses.replace(
        planner_config(port, tmp_path / "planner"), tensorboard=True, tensorboard_interval_s=0.2
    )
    stop = threading.Event()
    service = threading.Thread(target=run, args=(config, stop))
    service.start()
    try:
        client = PlannerClient(client_session_factory(port), TASK, worker_id="w0", timeout_s=2.0)
        rng = np.random.default_rng(0)
        for _ in range(12):
            path, goal = reach_episode(rng)
            client.publish_episode(path, goal, True, distance_threshold=0.05)
        client.publish_episode(
            np.zeros((51, 3), np.float32), np.zeros(3, np.float32), False, distance_threshold=0.05
        )  # never moves: received, not qualified

        def task_status() -> dict:
            return (client.status() or {}).get("tasks", {}).get(TASK, {})

        assert wait_for(lambda: task_status().get("ready") and task_status().get("pending_updates") == 0, 60)
        status = task_status()  # training is done: nothing changes from here on but the query counts
        for _ in range(3):
            assert client.plan(np.zeros(3), np.ones(3)) is not None
        assert client.plan(np.zeros(3), np.ones(3), k=2) is None  # refused: bad_k
        log_dir = tmp_path / "planner" / "tb" / TASK

        def series_caught_up() -> bool:
            got = scalars(log_dir) if log_dir.is_dir() else {}
            # the rate needs two points of the task: the second comes one interval (0.2 s) after the first
            return (
                got.get("queries/ok", [(0, 0)])[-1][1] == 3
                and got.get("queries/error_bad_k", [(0, 0)])[-1][1] == 1
                and "planner/train_steps_per_s" in got
            )

        assert wait_for(series_caught_up, 30)  # read while the service runs
        got = scalars(log_dir)
        assert got["planner/episodes_received"][-1] == (13, 13.0)
        assert got["planner/qualified_episodes"][-1][1] == status["qualified"] >= 6
        assert got["planner/buffer_fill"][-1][1] == status["qualified"]
        assert got["planner/train_steps"][-1][1] == status["train_steps"] > 0
        assert np.isfinite(got["planner/loss"][-1][1])
        assert got["planner/updates_per_episode_made"][-1][1] == pytest.approx(
            status["train_steps"] / status["qualified"]
        )
        assert got["planner/updates_dropped"][-1][1] == 0
        # training is done: the series' lag is the status's (the weights the planner plans with vs the trainer's)
        assert got["planner/lag_steps"][-1][1] == status["training"]["weights_behind_steps"]
        assert got["planner/ready"][-1][1] == 1.0
        assert "planner/train_steps_per_s" in got and "planner/lag_s" in got
        assert [step for step, _ in got["planner/episodes_received"]] == sorted(
            s for s, _ in got["planner/episodes_received"]
        )
        client.close()
    finally:
        stop.set()
        service.join(timeout=60)
