"""hp-worker end to end on FetchReach with tiny epochs: metrics files, checkpoints, resume,
eval, repeatable seeds, --help."""

import json
import subprocess
import sys
from dataclasses import asdict

import numpy as np
import pytest
import torch

from agent_worker.__main__ import EvalConfig, eval_worker_config, evaluate, run
from agent_worker.config import WorkerConfig
from agent_worker.ddpg import DDPGHyperParams
from agent_worker.loop import Worker
from agent_worker.metrics import read_metrics

TINY = dict(
    env="FetchReach-v4",
    cycles=2,
    updates=5,
    batch_size=32,
    test_episodes=2,
    progress=False,
    tensorboard=False,
    ddpg=DDPGHyperParams(hidden=32),
    buffer_size=10_000,
)

EXPECTED_KEYS = {
    "epoch",
    "test_success",
    "train_success",
    "critic_loss",
    "actor_loss",
    "q_mean",
    "episodes",
    "env_steps",
    "wall_time_s",
    "env_steps_per_s",
    "epoch_time_s",
}


def test_help_documents_every_flag():
    out = subprocess.run(
        [sys.executable, "-m", "agent_worker", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for flag in (
        "--env",
        "--seed",
        "--epochs",
        "--cycles",
        "--rollouts",
        "--updates",
        "--batch-size",
        "--replay-k",
        "--noise-eps",
        "--random-eps",
        "--planner",
        "--run-dir",
        "--test-episodes",
        "--gamma",
        "--polyak",
    ):
        assert flag in out
    out = subprocess.run(
        [sys.executable, "-m", "agent_worker", "eval", "--help"], capture_output=True, text=True, check=True
    ).stdout
    assert "--checkpoint" in out and "--episodes" in out


def test_metrics_checkpoint_resume_and_eval(tmp_path):
    run_dir = tmp_path / "run"
    history = run(WorkerConfig(epochs=2, run_dir=run_dir, **TINY))
    assert [m["epoch"] for m in history] == [0, 1]
    assert EXPECTED_KEYS <= set(history[-1])
    assert history[-1]["episodes"] == 2 * 2 * 2 and history[-1]["env_steps"] == 8 * 50
    rows = read_metrics(run_dir / "metrics.jsonl")
    assert [r["epoch"] for r in rows] == [0, 1]
    assert (run_dir / "metrics.csv").read_text().count("\n") == 3
    meta = json.loads((run_dir / "checkpoint" / "meta.json").read_text())
    assert meta["epoch"] == 2 and meta["episodes"] == 8

    # Same run dir, more epochs: resumes at epoch 2 with its counters, not from scratch.
    more = run(WorkerConfig(epochs=3, run_dir=run_dir, **TINY))
    assert [m["epoch"] for m in more] == [2]
    assert more[0]["episodes"] == 12
    assert [r["epoch"] for r in read_metrics(run_dir / "metrics.jsonl")] == [0, 1, 2]

    result = evaluate(EvalConfig(checkpoint=run_dir / "checkpoint", episodes=3))
    assert result["episodes"] == 3 and "success_rate" in result
    assert (result["trained_epochs"], result["trained_episodes"]) == (3, 12)  # the checkpoint's, read from its meta


def test_eval_plays_an_ant_checkpoint_on_the_ant_it_was_trained_on(tmp_path):
    # An ant trained with a gentler gear and ending on a flip is evaluated on that ant, not gymnasium's.
    trained = WorkerConfig(env="AntMazeU-v5", ant_gear=60.0, end_on_flip=True, subgoal_threshold_factor=3.0)
    meta = {"env": trained.env, "config": asdict(trained)}
    config = eval_worker_config(meta, EvalConfig(checkpoint=tmp_path, episodes=2, seed=5))
    assert (config.ant_gear, config.end_on_flip, config.subgoal_threshold_factor, config.seed) == (60.0, True, 3.0, 5)
    worker = Worker(config)
    assert np.all(worker.test_envs[0].unwrapped.model.actuator_gear[:, 0] == 60.0)
    # A checkpoint from before the flags: gymnasium's ant.
    old = {k: v for k, v in meta["config"].items() if k not in ("ant_gear", "end_on_flip", "subgoal_threshold_factor")}
    config = eval_worker_config({"env": trained.env, "config": old}, EvalConfig(checkpoint=tmp_path, episodes=2))
    assert (config.ant_gear, config.end_on_flip, config.subgoal_threshold_factor) == (None, False, 2.0)


def test_a_run_dir_whose_checkpoint_is_gone_starts_afresh_and_keeps_the_old_metrics(tmp_path):
    # Checkpoints are not committed: a fresh clone of a part-done run has its metrics and no checkpoint.
    run_dir = tmp_path / "run"
    run(WorkerConfig(epochs=2, run_dir=run_dir, **TINY))
    for f in (run_dir / "checkpoint").iterdir():
        f.unlink()
    again = run(WorkerConfig(epochs=1, run_dir=run_dir, **TINY))
    assert [m["epoch"] for m in again] == [0]
    assert [r["epoch"] for r in read_metrics(run_dir / "metrics.jsonl")] == [0]  # not 0, 1, 0
    assert [r["epoch"] for r in read_metrics(run_dir / "metrics.superseded-1.jsonl")] == [0, 1]


def test_same_seed_same_run(tmp_path):
    a = run(WorkerConfig(epochs=1, seed=7, run_dir=tmp_path / "a", **TINY))
    b = run(WorkerConfig(epochs=1, seed=7, run_dir=tmp_path / "b", **TINY))
    c = run(WorkerConfig(epochs=1, seed=8, run_dir=tmp_path / "c", **TINY))
    keys = ("critic_loss", "actor_loss", "q_mean", "train_success", "test_success")
    assert [a[0][k] for k in keys] == [b[0][k] for k in keys]
    assert a[0]["critic_loss"] != c[0]["critic_loss"]


def test_unknown_env_fails_with_clear_message(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "agent_worker", "--env", "FetchFly-v4", "--run-dir", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode != 0
    assert "unknown env id 'FetchFly-v4'" in proc.stderr


def test_hp_run_without_planner_is_the_lone_worker(tmp_path):
    """bench/experiments.py reuses the issue-2 worker benchmark as its HER arm: that is only honest if a
    worker started by `hp-run --planner off` learns exactly like a lone `hp-worker` with the same seed."""
    from agent_worker.__main__ import parse_args
    from agent_worker.config import PlannerMode
    from launcher.hp_run import free_port, worker_command
    from launcher.hp_run import parse_args as parse_run_args

    tiny = "--cycles 2 --updates 5 --batch-size 32 --test-episodes 2 --hidden 32 --buffer-size 10000 --no-tensorboard"
    hp_run = parse_run_args(
        [
            "--env",
            "FetchReach-v4",
            "--workers",
            "1",
            "--epochs",
            "1",
            "--cycles",
            "2",
            "--seed",
            "3",
            "--planner",
            PlannerMode.OFF.value,
            f"--worker-args={tiny}",
        ]
    )
    argv = worker_command(hp_run, 0, f"tcp/127.0.0.1:{free_port()}", tmp_path / "hp-run")
    assert argv[1:3] == ["-m", "agent_worker"]
    lone = parse_args(
        [
            "--env",
            "FetchReach-v4",
            "--seed",
            "3",
            "--epochs",
            "1",
            "--run-dir",
            str(tmp_path / "lone"),
            "--no-progress",
            *tiny.split(),
        ]
    )
    a, b = run(parse_args(argv[3:])), run(lone)
    keys = ("critic_loss", "actor_loss", "q_mean", "train_success", "test_success", "episodes")
    assert [a[0][k] for k in keys] == [b[0][k] for k in keys]


def test_a_run_stopped_and_resumed_is_the_run_that_never_stopped(tmp_path):
    """Long runs here are stopped and resumed all the time, and a paired comparison (HER and HP on one seed,
    the same training until the first plan) holds only if a resumed run is the run that never stopped: the
    envs' generators and MuJoCo state are checkpointed with the rest."""
    from agent_worker.loop import Worker

    class Stop(Exception):
        pass

    def stop_after_second_cycle(cycle: int) -> None:
        if cycle == 1:
            raise Stop

    config = WorkerConfig(epochs=2, seed=5, run_dir=tmp_path, **{**TINY, "env": "FetchPush-v4", "cycles": 3})
    straight = Worker(config)
    expected = [straight.train_epoch() for _ in range(2)]

    stopped = Worker(config)
    with pytest.raises(Stop):  # stopped inside epoch 0 ...
        stopped.train_epoch(stop_after_second_cycle)
    stopped.save(tmp_path / "mid")
    resumed = Worker(config)
    resumed.restore(tmp_path / "mid")
    got = [resumed.train_epoch()]
    resumed.save(tmp_path / "end")  # ... and again at its end
    again = Worker(config)
    again.restore(tmp_path / "end")
    got.append(again.train_epoch())

    keys = ("test_success", "train_success", "critic_loss", "actor_loss", "q_mean", "episodes", "env_steps")
    assert [[m[k] for k in keys] for m in got] == [[m[k] for k in keys] for m in expected]
    for a, b in zip(again.agent.actor.parameters(), straight.agent.actor.parameters()):
        assert torch.equal(a, b)
    np.testing.assert_array_equal(again.buffer.achieved_goals, straight.buffer.achieved_goals)


def test_a_run_stopped_mid_epoch_resumes_inside_that_epoch(tmp_path):
    """Stopping between cycles (SIGTERM) and resuming must keep every epoch at cycles x rollouts
    episodes, or runs stopped and resumed in different places no longer line up episode for episode."""
    from agent_worker.loop import Worker

    class Stop(Exception):
        pass

    def stop_after_second_cycle(cycle: int) -> None:
        if cycle == 1:
            raise Stop

    config = WorkerConfig(epochs=2, seed=5, run_dir=tmp_path, **{**TINY, "cycles": 3})
    worker = Worker(config)
    with pytest.raises(Stop):
        worker.train_epoch(stop_after_second_cycle)
    assert (worker.epoch, worker.episodes, worker.progress.cycle) == (0, 4, 2)
    worker.save(tmp_path / "ckpt")
    assert json.loads((tmp_path / "ckpt" / "meta.json").read_text())["epoch_progress"]["cycle"] == 2

    resumed = Worker(config)
    resumed.restore(tmp_path / "ckpt")
    seen = []

    def record(cycle: int) -> None:  # the epoch's metrics cover the cycles before the stop too
        seen.append((cycle, len(resumed.progress.successes), len(resumed.progress.critic_loss)))

    first = resumed.train_epoch(record)
    assert seen == [(2, 6, 3 * TINY["updates"])]
    assert (first["epoch"], first["episodes"], first["env_steps"]) == (0, 6, 300)
    assert len(resumed.buffer.lengths[: resumed.buffer.n_episodes]) == 6
    assert first["env_steps_per_s"] > 0 and first["epoch_time_s"] > 0
    second = resumed.train_epoch()
    assert (second["epoch"], second["episodes"], resumed.progress.cycle) == (1, 12, 0)


def test_hp_run_joins_a_pass_through_flag_given_twice(tmp_path):
    """bench_group.py adds its own --worker-args (test episodes) before the user's: the parser alone would keep
    only the last one and drop the rest without a word."""
    from agent_worker.__main__ import parse_args as parse_worker_args
    from launcher.hp_run import join_repeated_flags, parse_args, worker_command

    c = parse_args(
        [
            "--env",
            "FetchPush-v4",
            "--worker-args=--test-episodes 25 --no-tensorboard",
            "--workers",
            "2",
            "--worker-args",
            "--prioritize energy",
            "--planner-args=--keep-snapshots",
        ]
    )
    assert c.run.workers == 2 and c.run.planner_args == "--keep-snapshots" and c.planner.config.keep_snapshots
    argv = worker_command(c, 0, "tcp/127.0.0.1:1", tmp_path, rendezvous_port=2)
    worker = parse_worker_args(argv[3:])  # the flags of both strings reach the worker
    assert (worker.test_episodes, worker.tensorboard, worker.prioritize.value) == (25, False, "energy")
    assert join_repeated_flags(["--env", "X", "--worker-args="]) == ["--env", "X", "--worker-args="]
