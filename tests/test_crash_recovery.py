"""Crashes for real: a worker SIGKILLed in the middle of writing its checkpoint, corrupt checkpoint files, and
hp-run's supervision giving up. What must hold: a killed save resumes from the checkpoint before it and leaves
no temporary file behind once the next save is done; a checkpoint that cannot be read stops hp-worker with the
file's name and exit code 4, which hp-run does not restart; under torchrun (compose) the worker sets it aside
and starts fresh instead of looping; hp-run stops after --max-restarts with what to run to resume."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent_worker import checkpoint
from agent_worker.__main__ import main, parse_args, run
from agent_worker.config import WorkerConfig
from agent_worker.ddpg import DDPGHyperParams
from agent_worker.loop import Worker
from hp_common.atomic import TEMP_MARK, atomic_write, remove_stale_temp_files

TINY_FLAGS = [
    "--env",
    "FetchReach-v4",
    "--cycles",
    "2",
    "--updates",
    "2",
    "--batch-size",
    "16",
    "--hidden",
    "16",
    "--test-episodes",
    "2",
    "--buffer-size",
    "5000",
    "--no-progress",
    "--no-tensorboard",
]
TINY = dict(
    env="FetchReach-v4",
    cycles=2,
    updates=2,
    batch_size=16,
    test_episodes=2,
    ddpg=DDPGHyperParams(hidden=16),
    buffer_size=5000,
    progress=False,
    tensorboard=False,
)

# Runs hp-worker with a replay save that writes half its file, then waits to be killed: the SIGKILL lands
# inside atomic_write, between the temporary file's first bytes and its rename, on the second save.
SLOW_SECOND_REPLAY_SAVE = """
import sys, time
import numpy as np
from agent_worker import checkpoint
from agent_worker.__main__ import main

real_savez, calls = np.savez, []
def savez(f, **arrays):
    calls.append(1)
    if len(calls) == 2:
        f.write(b"PK\\x03\\x04 half a zip")
        f.flush()
        time.sleep(600)
    real_savez(f, **arrays)
checkpoint.np.savez = savez
main(sys.argv[1:])
"""


def temp_files(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if TEMP_MARK in p.name)


@pytest.mark.timeout(300)
def test_a_worker_killed_mid_save_resumes_and_its_next_save_leaves_no_temp_file(tmp_path, processes):
    run_dir = tmp_path / "run"
    ckpt = run_dir / "checkpoint"
    proc = subprocess.Popen(
        [sys.executable, "-c", SLOW_SECOND_REPLAY_SAVE, *TINY_FLAGS, "--epochs", "3", "--run-dir", str(run_dir)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    processes.append(proc)
    deadline = time.monotonic() + 240
    # The first save's replay has a temporary file too, for a moment: the second's is the one beside a checkpoint.
    while not (
        ckpt.is_dir() and checkpoint.has_checkpoint(ckpt) and any(n.startswith(".replay.npz") for n in temp_files(ckpt))
    ):
        assert proc.poll() is None and time.monotonic() < deadline, (
            proc.stdout.read() if proc.poll() is not None else ""
        )
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert temp_files(ckpt) == [f".replay.npz{checkpoint.STAGED_SUFFIX}{TEMP_MARK}{proc.pid}"]  # killed mid-write
    assert checkpoint.checkpoint_epoch(ckpt) == 1  # the save of epoch 2 never committed

    history = run(parse_args([*TINY_FLAGS, "--epochs", "3", "--run-dir", str(run_dir)]))  # the restarted worker
    assert [m["epoch"] for m in history] == [1, 2]  # it resumed at the last committed checkpoint
    assert temp_files(ckpt) == [] and not list(ckpt.glob("*" + checkpoint.STAGED_SUFFIX))
    assert not (ckpt / checkpoint.COMMIT_FILE).exists()
    assert checkpoint.checkpoint_epoch(ckpt) == 3
    epochs = [json.loads(line)["epoch"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert epochs == [0, 1, 2]  # epoch 1's row, written before the kill, was not written twice


def test_only_temp_files_of_dead_processes_are_removed(tmp_path):
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    dead = tmp_path / f".planner.pt{TEMP_MARK}{gone.pid}"
    live = tmp_path / f".planner.pt{TEMP_MARK}{os.getppid()}"  # a live process (pytest's parent)
    mine = tmp_path / f".planner.pt{TEMP_MARK}{os.getpid()}"
    for p in (dead, live, mine):
        p.write_bytes(b"half")
    assert remove_stale_temp_files(tmp_path) == [dead]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, mine.name])
    atomic_write(tmp_path / "planner.pt", lambda p: p.write_bytes(b"whole"))  # this process's next save
    assert not mine.exists() and (tmp_path / "planner.pt").read_bytes() == b"whole"


def test_the_planner_save_removes_the_temp_file_of_a_planner_killed_mid_save(tmp_path):
    from planner_service import checkpoint as planner_ckpt

    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    stale = tmp_path / "FetchPush-v4" / f".planner.pt{TEMP_MARK}{gone.pid}"
    stale.parent.mkdir()
    stale.write_bytes(b"torn")
    planner_ckpt.save(tmp_path, "FetchPush-v4", {"x": 1})
    assert sorted(p.name for p in stale.parent.iterdir()) == ["planner.pt"]


# ---- corrupt checkpoints ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("trained") / "run"
    run(WorkerConfig(epochs=1, run_dir=run_dir, **TINY))
    return run_dir


def damage(run_dir: Path, name: str) -> Path:
    path = run_dir / "checkpoint" / name
    if name == checkpoint.META_FILE:
        path.write_text('{"env": "FetchReach-v4", "epoch": ')  # cut off mid-write
    else:
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 3])  # truncated
    return path


@pytest.mark.timeout(300)
@pytest.mark.parametrize("name", [checkpoint.POLICY_FILE, checkpoint.META_FILE, checkpoint.REPLAY_FILE])
def test_a_corrupt_checkpoint_stops_the_worker_with_the_file_named_and_exit_code_4(trained_run, tmp_path, capsys, name):
    run_dir = tmp_path / "run"
    shutil.copytree(trained_run, run_dir)
    path = damage(run_dir, name)
    with pytest.raises(SystemExit) as exit_:  # hp-worker's main, as the command runs it
        main([*TINY_FLAGS, "--epochs", "2", "--run-dir", str(run_dir)])
    err = capsys.readouterr().err
    assert exit_.value.code == checkpoint.EXIT_CORRUPT_CHECKPOINT == 4, err
    assert f"hp-worker: the checkpoint cannot be used: {path}" in err and "Traceback" not in err, err
    assert f"move {run_dir / 'checkpoint'} aside" in err
    assert (run_dir / "checkpoint").is_dir() and path.exists()  # left as it was, for the user to decide


def test_a_meta_file_without_its_fields_is_a_corrupt_checkpoint(trained_run, tmp_path):
    ckpt = tmp_path / "checkpoint"
    shutil.copytree(trained_run / "checkpoint", ckpt)
    meta = json.loads((ckpt / checkpoint.META_FILE).read_text())
    del meta["rng"]
    (ckpt / checkpoint.META_FILE).write_text(json.dumps(meta))
    with pytest.raises(checkpoint.CorruptCheckpoint, match=f"{ckpt / checkpoint.META_FILE}: KeyError"):
        Worker(WorkerConfig(**TINY)).restore(ckpt)


@pytest.mark.timeout(300)
def test_under_torchrun_a_corrupt_checkpoint_is_set_aside_and_the_worker_starts_fresh(
    trained_run, tmp_path, monkeypatch
):
    run_dir = tmp_path / "run"
    shutil.copytree(trained_run, run_dir)
    damage(run_dir, checkpoint.POLICY_FILE)
    monkeypatch.setenv("TORCHELASTIC_RUN_ID", "test")  # as torchrun starts its workers (compose's agents)
    monkeypatch.setenv("LOCAL_RANK", "0")
    history = run(parse_args([*TINY_FLAGS, "--epochs", "1", "--run-dir", str(run_dir)]))
    assert [m["epoch"] for m in history] == [0]  # from scratch: it was a lone worker
    [aside] = run_dir.glob("checkpoint.corrupt-*")
    [line] = [x for x in (run_dir / "worker.log").read_text().splitlines() if "cannot be used" in x]
    assert str(run_dir / "checkpoint" / checkpoint.POLICY_FILE) in line and str(aside) in line
    assert checkpoint.checkpoint_epoch(run_dir / "checkpoint") == 1 and (aside / checkpoint.META_FILE).is_file()


# ---- hp-run's supervision --------------------------------------------------------------------------------------
def fake_worker(code: int) -> list[str]:
    return [sys.executable, "-c", f"print('fake worker exits {code}'); raise SystemExit({code})"]


def hp_run(tmp_path, monkeypatch, code: int, *flags: str) -> tuple[int, Path, str]:
    """hp-run's main with every worker a process that exits `code` at once; returns its exit code, run directory
    and the command line it was given."""
    from launcher import hp_run as launcher

    monkeypatch.setattr(launcher, "worker_command", lambda *args, **kw: fake_worker(code))
    run_dir = tmp_path / "hp"
    args = [
        "--env",
        "FetchReach-v4",
        "--planner",
        "off",
        "--run-dir",
        str(run_dir),
        "--stop-timeout-s",
        "5",
        "--group-timeout-s",
        "5",
        *flags,
    ]
    monkeypatch.setattr(sys, "argv", ["hp-run", *args])
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}  # main() installs its own
    try:
        rc = launcher.main(launcher.parse_args(args))
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    return rc, run_dir, " ".join(args)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("independent", [True, False])
def test_hp_run_gives_up_after_max_restarts_and_says_how_to_resume(tmp_path, monkeypatch, capsys, independent):
    flags = ["--max-restarts", "2", "--workers", "2", *(["--independent"] if independent else [])]
    rc, run_dir, args = hp_run(tmp_path, monkeypatch, 1, *flags)
    out = capsys.readouterr().out
    assert rc == 1
    if independent:
        assert "hp-run: gave up: worker-0 died (exit code 1) after 2 restarts:\n  fake worker exits 1" in out, out
    else:  # (worker-1 is named too where it had exited by then)
        assert "hp-run: gave up: the training group lost a member (worker-0 exit code 1" in out, out
        assert "again after 2 restarts; its checkpoints (epoch 0) are intact" in out, out
    assert f"hp-run: to resume from the last checkpoints: hp-run {args}\n" in out, out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["restarts"]["worker-0"] == 2 and summary["exit_codes"]["worker-0"] == 1
    # Started once and restarted twice: three runs in its log.
    assert (run_dir / "worker-0" / "stdout.log").read_text().count("fake worker exits 1") == 3


@pytest.mark.timeout(120)
@pytest.mark.parametrize("code", [checkpoint.EXIT_CORRUPT_CHECKPOINT, 2])
def test_hp_run_never_restarts_a_worker_that_refused_its_checkpoint_or_flags(tmp_path, monkeypatch, capsys, code):
    rc, run_dir, _ = hp_run(tmp_path, monkeypatch, code, "--max-restarts", "3", "--workers", "1")
    out = capsys.readouterr().out
    assert rc == 1 and f"hp-run: gave up: worker-0 refused to run:\n  fake worker exits {code}" in out, out
    assert json.loads((run_dir / "summary.json").read_text())["restarts"]["worker-0"] == 0
    assert (run_dir / "worker-0" / "stdout.log").read_text().count("fake worker exits") == 1
