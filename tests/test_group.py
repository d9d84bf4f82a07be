"""Training groups: N hp-worker processes train one policy (torch.distributed, gloo, on 127.0.0.1).

Real groups of separate processes: every member ends with the same weights, target networks,
optimiser state and normalisers; a group of one is the lone worker step for step; a member
killed with SIGKILL stops the rest at once with their checkpoints intact, and hp-run restarts
the group from them."""

import hashlib
import ipaddress
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from agent_worker.checkpoint import load_meta, load_training
from agent_worker.config import WorkerConfig
from agent_worker.ddpg import DDPGHyperParams
from agent_worker.group import EXIT_GROUP_LOST, LoneGroup, TorchGroup
from agent_worker.loop import Worker
from agent_worker.metrics import read_metrics
from hp_common.normalizer import RunningNormalizer
from planner_service import checkpoint as planner_checkpoint
from protocol.outbox import peek
from tests.conftest import free_port, wait_for

TINY = [
    "--env",
    "FetchReach-v4",
    "--cycles",
    "3",
    "--updates",
    "5",
    "--batch-size",
    "32",
    "--test-episodes",
    "2",
    "--hidden",
    "32",
    "--buffer-size",
    "10000",
    "--no-tensorboard",
    "--no-progress",
]


def member(rank: int, size: int, port: int, run_dir, *extra: str, timeout_s: int = 60) -> list[str]:
    return [
        sys.executable,
        "-m",
        "agent_worker",
        *TINY,
        "--seed",
        str(rank),
        "--run-dir",
        str(run_dir / f"w{rank}"),
        "--group-size",
        str(size),
        "--group-rank",
        str(rank),
        "--group-rendezvous",
        f"tcp://127.0.0.1:{port}",
        "--group-timeout-s",
        str(timeout_s),
        *extra,
    ]


def start_group(size: int, run_dir, *extra: str, timeout_s: int = 60) -> list[subprocess.Popen]:
    port = free_port()
    run_dir.mkdir(parents=True, exist_ok=True)
    return [
        subprocess.Popen(
            member(r, size, port, run_dir, *extra, timeout_s=timeout_s),
            stdout=open(run_dir / f"{r}.log", "a"),
            stderr=subprocess.STDOUT,
        )
        for r in range(size)
    ]


def tensor_checksums(state: dict, prefix: str = "") -> dict[str, str]:
    out = {}
    for key, value in state.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(tensor_checksums(value, name + "."))
        elif isinstance(value, torch.Tensor):
            out[name] = hashlib.sha256(value.detach().contiguous().numpy().tobytes()).hexdigest()
    return out


def test_normaliser_group_path_is_the_plain_update():
    rng = np.random.default_rng(0)
    a, b = RunningNormalizer(4), RunningNormalizer(4)
    for _ in range(3):
        x = rng.normal(size=(50, 4))
        a.update(x)
        b.add_stats(b.batch_stats(x[:20]) + b.batch_stats(x[20:]))  # two members' sums, added once
    assert b.count == a.count == 150
    np.testing.assert_allclose(b.mean, a.mean, rtol=1e-6)
    np.testing.assert_allclose(b.std, a.std, rtol=1e-6)


def test_a_group_of_one_is_the_lone_worker_step_for_step(tmp_path):
    config = WorkerConfig(
        env="FetchReach-v4",
        epochs=1,
        cycles=3,
        updates=5,
        batch_size=32,
        test_episodes=2,
        progress=False,
        tensorboard=False,
        ddpg=DDPGHyperParams(hidden=32),
        buffer_size=10_000,
        seed=4,
        run_dir=tmp_path,
    )
    lone = Worker(config).train_epoch()
    group = TorchGroup(f"tcp://127.0.0.1:{free_port()}", 0, 1, timeout_s=30)
    try:
        worker = Worker(config, group=group)
        assert worker.join_group() == 0
        grouped = worker.train_epoch()
    finally:
        group.close()
    keys = ("critic_loss", "actor_loss", "q_mean", "train_success", "test_success", "episodes", "env_steps")
    assert [grouped[k] for k in keys] == [lone[k] for k in keys]
    assert group.sync_time_s > 0  # it really went through the collectives
    assert LoneGroup().sum(np.array([1.0, 2.0])).tolist() == [1.0, 2.0]


@pytest.mark.timeout(300)
def test_three_members_hold_identical_state_after_real_updates(tmp_path, processes):
    processes += start_group(3, tmp_path, "--epochs", "2")
    assert [p.wait(timeout=240) for p in processes] == [0, 0, 0], [
        (tmp_path / f"{r}.log").read_text()[-2000:] for r in range(3)
    ]
    states = [load_training(tmp_path / f"w{r}" / "checkpoint") for r in range(3)]
    sums = [tensor_checksums({k: v for k, v in s.items() if k != "torch_rng"}) for s in states]
    for name in (
        "actor.net.0.weight",
        "critic.net.6.bias",
        "actor_target.net.0.weight",
        "critic_target.net.0.weight",
        "critic_opt.state.0.exp_avg_sq",
        "actor_opt.state.7.exp_avg",
        "obs_norm.sumsq",
        "goal_norm.count",
    ):
        assert name in sums[0], sorted(sums[0])
    assert sums[1] == sums[0] and sums[2] == sums[0]
    # Each member kept its own episodes: the normalisers counted all three members' samples.
    metas = [load_meta(tmp_path / f"w{r}" / "checkpoint") for r in range(3)]
    assert [m["episodes"] for m in metas] == [12, 12, 12] and [m["group_rank"] for m in metas] == [0, 1, 2]
    assert int(states[0]["obs_norm"]["count"]) == 3 * 12 * 50
    rows = [read_metrics(tmp_path / f"w{r}" / "metrics.jsonl") for r in range(3)]
    last = rows[0][-1]
    assert (last["group_size"], last["group_episodes"], last["group_test_episodes"]) == (3, 36, 6)
    assert all(r[-1]["group_test_success"] == last["group_test_success"] for r in rows)
    assert 0 < last["sync_share"] < 1
    # Different envs and exploration per member: their own losses differ, their weights do not.
    assert len({r[-1]["critic_loss"] for r in rows}) == 3


@pytest.mark.timeout(300)
def test_members_with_other_settings_refuse_to_train_together(tmp_path, processes):
    port = free_port()
    processes += [
        subprocess.Popen(member(0, 2, port, tmp_path, "--epochs", "1"), stderr=subprocess.PIPE, text=True),
        subprocess.Popen(
            member(1, 2, port, tmp_path, "--epochs", "1", "--updates", "7"), stderr=subprocess.PIPE, text=True
        ),
    ]
    outs = [p.communicate(timeout=120)[1] for p in processes]
    assert [p.returncode for p in processes] == [2, 2]
    assert all("disagree on settings" in out for out in outs), outs
    assert "(rank 0's value, this one's): {'updates': (5, 7)}" in outs[1]


@pytest.mark.timeout(600)
def test_a_killed_member_stops_the_others_at_once_with_their_checkpoints_intact(tmp_path, processes):
    # A group timeout of 600 s, so that a survivor stopping within 120 s of the kill can only have seen the
    # closed connection: no collective timed out.
    processes += start_group(2, tmp_path, "--epochs", "1000", timeout_s=600)
    metrics = tmp_path / "w0" / "metrics.jsonl"
    assert wait_for(lambda: len(read_metrics(metrics)) >= 2, timeout_s=200)
    processes[1].send_signal(signal.SIGKILL)
    try:
        code = processes[0].wait(timeout=120)
    except subprocess.TimeoutExpired:
        pytest.fail("the survivor did not notice the killed member within 120 s (its group timeout is 600 s)")
    assert code == EXIT_GROUP_LOST
    log = (tmp_path / "0.log").read_text()
    assert "the training group lost a member" in log and "is intact" in log
    # The survivor's checkpoint is whole and resumes: the same group restarted goes on from it.
    epoch = load_meta(tmp_path / "w0" / "checkpoint")["epoch"]
    assert epoch >= 2
    processes.clear()
    processes += start_group(2, tmp_path, "--epochs", str(epoch + 1))
    assert [p.wait(timeout=200) for p in processes] == [0, 0]
    assert read_metrics(metrics)[-1]["epoch"] == epoch
    assert "training state from rank" in (tmp_path / "w1" / "worker.log").read_text()


def test_a_member_asked_to_stop_stops_the_group_and_the_others_exit_to_be_restarted(tmp_path, processes):
    """SIGTERM to one member (its container restarted, say): the whole group stops at one cycle and
    checkpoints; the member asked exits 0, the others exit EXIT_GROUP_LOST so that torchrun or hp-run
    restarts them to wait for it (exit 0 would tell torchrun they are done, and the group could never
    form again)."""
    processes += start_group(2, tmp_path, "--epochs", "1000")
    assert wait_for(lambda: len(read_metrics(tmp_path / "w0" / "metrics.jsonl")) >= 1, timeout_s=200)
    processes[1].send_signal(signal.SIGTERM)
    assert [processes[0].wait(timeout=120), processes[1].wait(timeout=120)] == [EXIT_GROUP_LOST, 0]
    assert "another member of the training group was asked to stop" in (tmp_path / "0.log").read_text()
    metas = [load_meta(tmp_path / f"w{r}" / "checkpoint") for r in (0, 1)]
    # Stopped at the same cycle of the same epoch. (The rest of epoch_progress is each member's own: its losses on
    # its own batches, its timings; comparing all of it failed whenever the stop came after a cycle's updates.)
    stopped_at = [(m["epoch"], m["epoch_progress"]["cycle"], m["epoch_progress"]["env_steps"]) for m in metas]
    assert stopped_at[0] == stopped_at[1]
    processes.clear()  # restarted together, they go on from that cycle
    processes += start_group(2, tmp_path, "--epochs", str(metas[0]["epoch"] + 1))
    assert [p.wait(timeout=200) for p in processes] == [0, 0]
    assert (
        f"at epoch {metas[0]['epoch']} cycle {metas[0]['epoch_progress']['cycle']}"
        in (tmp_path / "w0" / "worker.log").read_text()
    )


@pytest.mark.timeout(600)
def test_hp_run_restarts_a_dead_planner_and_a_dead_members_group(tmp_path):
    out_path = tmp_path / "hp-run.out"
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
            "8",
            "--cycles",
            "3",
            "--warmup-episodes",
            "4",
            "--port",
            "0",
            "--run-dir",
            str(tmp_path / "run"),
            "--group-timeout-s",
            "60",
            "--worker-args=--updates 3 --batch-size 32 --hidden 32 --test-episodes 2 --no-tensorboard",
            "--planner-args=--qualify-factor 0.5 --min-train-steps 20",
        ],
        stdout=open(out_path, "w"),
        stderr=subprocess.STDOUT,
        text=True,
    )
    run = tmp_path / "run"
    try:
        assert wait_for(lambda: len(read_metrics(run / "worker-0" / "metrics.jsonl")) >= 2, timeout_s=200)
        summary = lambda: out_path.read_text()  # noqa: E731
        # Kill the planner: hp-run restarts it from its checkpoint. Its trainer, forked from it, has the same
        # command line: the planner is the oldest of the two, and the trainer exits with it.
        pids = subprocess.run(["pgrep", "-f", f"planner_service.*{run}"], capture_output=True, text=True).stdout.split()
        assert len(pids) == 2, pids
        pids = subprocess.run(
            ["pgrep", "-o", "-f", f"planner_service.*{run}"], capture_output=True, text=True
        ).stdout.split()
        subprocess.run(["kill", "-9", pids[0]], check=True)
        assert wait_for(lambda: "planner restarted" in summary(), timeout_s=60), summary()
        # Kill a member: the other stops, hp-run restarts the group, the run finishes.
        pids = subprocess.run(
            ["pgrep", "-f", f"agent_worker.*{run / 'worker-1'}"], capture_output=True, text=True
        ).stdout.split()
        assert len(pids) == 1, pids
        subprocess.run(["kill", "-9", pids[0]], check=True)
        assert proc.wait(timeout=400) == 0, summary()
    finally:
        if proc.poll() is None:
            proc.kill()
    out = out_path.read_text()
    # One line per epoch of the group, with the planner's warm-up progress (or the model it plans with).
    lines = [line for line in out.splitlines() if line.startswith("group of 2 epoch")]
    assert len(lines) >= 8 and all("| planner: " in x for x in lines), out
    assert (
        sum(
            bool(
                re.search(
                    r"planner: (warm-up \d+/4 qualified episodes|training \d+/20 steps|plans v\d+ \(\d+ qualified)", x
                )
            )
            for x in lines
        )
        >= 4
    ), out  # the lines printed while the planner was down say "not answering"
    assert "the planner exited (killed by SIGKILL); restarting it from its checkpoint" in out
    assert "the training group lost a member (worker-1 killed by SIGKILL)" in out and "restarting the group" in out
    for i in range(2):  # both members finished every epoch, each epoch written once
        assert [r["epoch"] for r in read_metrics(run / f"worker-{i}" / "metrics.jsonl")] == list(range(8))
    assert json.loads((run / "summary.json").read_text())["restarts"] == {"worker-0": 1, "worker-1": 1, "planner": 1}
    # The planner's status knows the group (named after the run directory) and both its members.
    status_lines = [x for x in (run / "planner" / "planner.log").read_text().splitlines() if "status: workers" in x]
    assert "FetchReach-v4: " in status_lines[-1] and status_lines[-1].endswith(" group run 2/2"), status_lines[-1]
    # Each restarted member went on with its stream, from its outbox (run/worker-<i>/outbox): one stream per
    # worker in the planner's last checkpoint, the outbox's, with every seq of it seen and none lost.
    state = planner_checkpoint.load(
        planner_checkpoint.task_dir(run / "planner", "FetchReach-v4") / planner_checkpoint.FILE_NAME
    )
    streams: dict[str, list[str]] = {}
    for worker, stream, hi, above, max_seen, lost, *_ in state["tracker"]["streams"]:
        streams.setdefault(worker, []).append(stream)
        assert (above, lost, max_seen) == ([], 0, hi - 1), (worker, stream, hi, above, max_seen, lost)
    assert streams == {f"worker-{i}": [peek(run / f"worker-{i}" / "outbox")[0]] for i in range(2)}, streams


def test_hp_run_names_a_taken_port_and_the_flag_to_change_it(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "launcher",
                "--env",
                "FetchReach-v4",
                "--port",
                str(port),
                "--run-dir",
                str(tmp_path),
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert proc.returncode == 2
    assert f"port {port} on 127.0.0.1 is taken" in proc.stderr and "--port 0" in proc.stderr
    assert not (tmp_path / "worker-0").exists()


def test_a_checkpoint_of_another_group_size_is_refused(tmp_path):
    from agent_worker.group import GroupMismatch

    config = WorkerConfig(
        env="FetchReach-v4",
        epochs=1,
        cycles=1,
        updates=1,
        batch_size=8,
        test_episodes=1,
        progress=False,
        tensorboard=False,
        ddpg=DDPGHyperParams(hidden=8),
        buffer_size=1000,
        run_dir=tmp_path,
    )
    Worker(config).save(tmp_path / "ckpt")

    class PairOfRankZero(LoneGroup):  # restore() looks only at the size; no collective is reached
        size = 2

    with pytest.raises(GroupMismatch, match="training group of 1, and this group has 2"):
        Worker(config, group=PairOfRankZero()).restore(tmp_path / "ckpt")


@pytest.mark.timeout(600)  # its waits: 200 s to the first checkpoints, then 300 s to the end
def test_torchrun_agents_meet_at_the_rendezvous_service_and_restart_a_killed_member(tmp_path, processes):
    """The docker compose path, on 127.0.0.1: `hp-worker rendezvous` hosts the store, two torchrun agents
    (each in its own directory, as each container has its own) form one group; a member SIGKILLed after
    its first checkpoint makes both agents restart the group, which resumes from the checkpoints."""
    port = free_port()
    processes.append(
        subprocess.Popen(
            [sys.executable, "-m", "agent_worker", "rendezvous", "--host", "127.0.0.1", "--port", str(port)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    )
    torchrun = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes=2",
        "--nproc-per-node=1",
        "--rdzv-backend=c10d",
        f"--rdzv-endpoint=127.0.0.1:{port}",
        "--rdzv-conf=is_host=false",
        "--rdzv-id=test",
        "--max-restarts=2",
        "-m",
        "agent_worker",
        *TINY,
        "--epochs",
        "4",
        "--seed",
        "-1",
        "--group-timeout-s",
        "90",
    ]
    # A hang of both agents after the kill was seen once (1 run in ~30), cause not confirmed. The likeliest
    # one known: without torchrun's shared store its rank 0 agent picks MASTER_PORT by binding port 0 and
    # closing it (torch's get_free_port), and another process of this suite (tests run in parallel) can
    # take the port before rank 0's worker binds it, so that group never forms. Hence one restart more than
    # the kill needs, and a group timeout of 90 s (not 300): a group that does not form ends in a restart or
    # an error well within this test's waits, with the agents' logs, instead of a hang.
    for node in ("a", "b"):
        (tmp_path / node).mkdir()
        processes.append(
            subprocess.Popen(
                torchrun,
                cwd=tmp_path / node,
                stdout=open(tmp_path / f"{node}.log", "w"),
                stderr=subprocess.STDOUT,
                env={**os.environ, "TORCH_DISABLE_SHARE_RDZV_TCP_STORE": "1"},
            )
        )
    agents = processes[1:]
    assert wait_for(
        lambda: all(
            (d := next(iter((tmp_path / n / "runs").glob("*")), None)) is not None
            and (d / "checkpoint" / "meta.json").is_file()
            for n in ("a", "b")
        ),
        timeout_s=200,
    )
    run_dirs = [next(iter((tmp_path / n / "runs").glob("*"))) for n in ("a", "b")]
    assert run_dirs[0].name.endswith("-l0")  # <host>-l<local rank>: the id a restart keeps
    member_pid = subprocess.run(["pgrep", "-P", str(agents[1].pid)], capture_output=True, text=True).stdout.split()
    assert len(member_pid) == 1, member_pid
    subprocess.run(["kill", "-9", member_pid[0]], check=True)

    def logs() -> list[str]:
        return [(tmp_path / f"{n}.log").read_text()[-3000:] for n in "ab"]

    try:
        codes = [a.wait(timeout=300) for a in agents]
    except subprocess.TimeoutExpired:
        pytest.fail(f"the group did not finish within 300 s of the kill; the agents' logs: {logs()}")
    assert codes == [0, 0], logs()
    for d in run_dirs:
        assert [r["epoch"] for r in read_metrics(d / "metrics.jsonl")] == list(range(4))
        assert "resumed from" in (d / "worker.log").read_text()
    sums = [
        tensor_checksums({k: v for k, v in load_training(d / "checkpoint").items() if k != "torch_rng"})
        for d in run_dirs
    ]
    assert sums[0] == sums[1]


@pytest.mark.timeout(300)
def test_a_member_that_comes_to_a_closed_rendezvous_exits_0_with_why_instead_of_looping(tmp_path, processes):
    """compose's agents run `hp-worker torchrun`. A torchrun that ends (its group finished, or it gave up) closes
    its rendezvous, and the rendezvous service keeps it closed: plain torchrun then fails at once every time it
    is started again, which under `restart: on-failure` was a container restarted forever (seen on a live stack:
    10 restarts in 100 s). hp-worker torchrun says why and exits 0, so the container stays down."""
    port = free_port()
    processes.append(
        subprocess.Popen(
            [sys.executable, "-m", "agent_worker", "rendezvous", "--host", "127.0.0.1", "--port", str(port)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    )
    flags = [
        "--nnodes=1",
        "--nproc-per-node=1",
        "--rdzv-backend=c10d",
        f"--rdzv-endpoint=127.0.0.1:{port}",
        "--rdzv-conf=is_host=false",
        "--rdzv-id=closed-test",
        "--max-restarts=0",
        "--no-python",
        "true",  # the program: a member that finishes at once
    ]
    ours = [sys.executable, "-m", "agent_worker", "torchrun", *flags]
    env = {**os.environ, "TORCH_DISABLE_SHARE_RDZV_TCP_STORE": "1"}
    assert wait_for(lambda: not port_free(port), timeout_s=60)
    first = subprocess.run(ours, capture_output=True, text=True, timeout=120, env=env)
    assert first.returncode == 0 and "closed" not in first.stderr, first.stderr[-2000:]
    plain = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", *flags], capture_output=True, text=True, timeout=120, env=env
    )
    assert plain.returncode != 0 and "RendezvousClosedError" in plain.stderr, plain.stderr[-2000:]
    again = subprocess.run(ours, capture_output=True, text=True, timeout=120, env=env)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "the rendezvous of training group 'closed-test'" in again.stderr and "is closed" in again.stderr
    assert "docker compose restart rendezvous" in again.stderr and "Traceback" not in again.stderr


def port_free(port: int) -> bool:
    import socket

    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


@pytest.mark.timeout(300)
def test_hp_run_restarts_a_dead_independent_worker_alone(tmp_path):
    out_path = tmp_path / "hp-run.out"
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "launcher",
            "--env",
            "FetchReach-v4",
            "--workers",
            "2",
            "--independent",
            "--planner",
            "off",
            "--epochs",
            "6",
            "--cycles",
            "2",
            "--run-dir",
            str(run),
            "--worker-args=--updates 3 --batch-size 32 --hidden 32 --test-episodes 2 --no-tensorboard",
        ],
        stdout=open(out_path, "w"),
        stderr=subprocess.STDOUT,
    )
    try:
        assert wait_for(lambda: len(read_metrics(run / "worker-1" / "metrics.jsonl")) >= 2, timeout_s=200)
        pids = subprocess.run(
            ["pgrep", "-f", f"agent_worker.*{run / 'worker-1'}"], capture_output=True, text=True
        ).stdout.split()
        assert len(pids) == 1, pids
        subprocess.run(["kill", "-9", pids[0]], check=True)
        assert proc.wait(timeout=250) == 0, out_path.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
    out = out_path.read_text()
    assert "worker-1 died (killed by SIGKILL); restarting it from its checkpoint" in out
    assert "training group" not in out and "2 independent worker(s)" in out
    for i in range(2):  # separate learners: no group was formed
        config = json.loads((run / f"worker-{i}" / "config.json").read_text())
        assert (config["group_size"], config["group_rendezvous"]) == (1, None)
    assert json.loads((run / "summary.json").read_text())["restarts"] == {"worker-0": 0, "worker-1": 1}
    for i in range(2):
        assert [r["epoch"] for r in read_metrics(run / f"worker-{i}" / "metrics.jsonl")] == list(range(6))


QUICK = [
    "--env",
    "FetchReach-v4",
    "--epochs",
    "1",
    "--cycles",
    "1",
    "--updates",
    "2",
    "--batch-size",
    "16",
    "--test-episodes",
    "1",
    "--hidden",
    "16",
    "--buffer-size",
    "2000",
    "--no-tensorboard",
    "--no-progress",
]


@pytest.mark.timeout(900)
def test_a_finished_group_exits_cleanly_every_time(tmp_path, processes):
    """Rank 0 hosts the group's store: leaving before its peers were done with it aborted one member at exit
    ("terminate called without an active exception", -6) after a run that had finished, in 2 of 4 groups of 2
    on an idle 2-core VM. Every member now leaves together (barrier, then rank 0 waits for the others)."""
    failures = []
    for attempt in range(6):
        size = 2 if attempt % 3 else 3
        port = free_port()
        run = tmp_path / f"g{attempt}"
        run.mkdir()
        group = [
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "agent_worker",
                    *QUICK,
                    "--seed",
                    str(r),
                    "--run-dir",
                    str(run / f"w{r}"),
                    "--group-size",
                    str(size),
                    "--group-rank",
                    str(r),
                    "--group-rendezvous",
                    f"tcp://127.0.0.1:{port}",
                    "--group-timeout-s",
                    "60",
                ],
                stdout=open(run / f"{r}.log", "w"),
                stderr=subprocess.STDOUT,
            )
            for r in range(size)
        ]
        processes += group
        codes = [p.wait(timeout=300) for p in group]
        if codes != [0] * size:
            failures.append((attempt, codes, [(run / f"{r}.log").read_text()[-300:] for r in range(size)]))
    assert not failures, failures


def _listening_addresses(pid: int) -> list[str]:
    """The local addresses of the TCP sockets process `pid` listens on (from /proc: no extra package)."""
    inodes = set()
    for fd in (Path(f"/proc/{pid}/fd")).iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for table in ("tcp", "tcp6"):
        for row in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            cols = row.split()
            if cols[3] == "0A" and cols[9] in inodes:  # 0A: LISTEN
                addr_hex, port_hex = cols[1].split(":")
                raw = bytes.fromhex(addr_hex)
                # /proc writes each 32-bit word of the address in host (little-endian) order
                raw = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
                found.append(f"{ipaddress.ip_address(raw)}:{int(port_hex, 16)}")
    return found


@pytest.mark.timeout(300)
def test_a_group_on_loopback_listens_on_loopback_only(tmp_path, processes):
    """c10d's TCPStore binds every interface when it opens its port, so rank 0 of a group meeting at
    tcp://127.0.0.1:port was reachable from other hosts, unauthenticated. Now it listens on the rendezvous
    address alone, and gloo's own connections stay on loopback too."""
    processes += start_group(2, tmp_path, "--epochs", "1000")
    assert wait_for(lambda: len(read_metrics(tmp_path / "w0" / "metrics.jsonl")) >= 1, timeout_s=200)
    addresses = {p.pid: _listening_addresses(p.pid) for p in processes}
    assert addresses[processes[0].pid], "rank 0 hosts the store: it must listen somewhere"
    for pid, listening in addresses.items():
        assert all(ipaddress.ip_address(a.rsplit(":", 1)[0]).is_loopback for a in listening), (pid, listening)


def test_a_rendezvous_that_is_not_tcp_host_port_is_a_clear_error():
    from agent_worker.group import GroupMismatch, parse_tcp_rendezvous

    assert parse_tcp_rendezvous("tcp://127.0.0.1:29500") == ("127.0.0.1", 29500)
    assert parse_tcp_rendezvous("tcp://[::1]:29500") == ("::1", 29500)
    for bad in ("127.0.0.1:29500", "tcp://127.0.0.1", "file:///tmp/x"):
        with pytest.raises(GroupMismatch, match="is not tcp://"):
            parse_tcp_rendezvous(bad)


TORCHRUN_RANK0 = """
import json, os, sys
from agent_worker.group import GroupLost, TorchGroup
from tests.test_group import _listening_addresses
try:
    group = TorchGroup("env://", None, None, timeout_s=20)
except GroupLost as exc:
    print(json.dumps({"lost": str(exc)}))
    sys.exit(0)
print(json.dumps({"listening": _listening_addresses(os.getpid()), "rank": group.rank, "size": group.size}))
group.close()
"""


@pytest.mark.timeout(120)
def test_under_torchrun_rank_0s_store_listens_on_master_addr_alone():
    """torch's env:// store binds every interface (seen across hosts: `:::<port>`); rank 0's worker (torchrun's
    store not shared, TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1) opens it on MASTER_ADDR, rank 0's --local-addr. A
    MASTER_ADDR that is none of this machine's is a clear error naming the flag, not a bind on every address."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("TORCHELASTIC_", "GLOO_"))}
    env.update(RANK="0", WORLD_SIZE="1", MASTER_PORT=str(port), PYTHONPATH=os.environ.get("PYTHONPATH", "."))

    def run(master_addr: str) -> dict:
        out = subprocess.run(
            [sys.executable, "-c", TORCHRUN_RANK0],
            env={**env, "MASTER_ADDR": master_addr},
            capture_output=True,
            text=True,
            timeout=100,
        )
        assert out.returncode == 0, out.stderr[-3000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    formed = run("127.0.0.1")
    assert (formed["rank"], formed["size"]) == (0, 1)
    assert f"127.0.0.1:{port}" in formed["listening"], formed
    assert all(ipaddress.ip_address(a.rsplit(":", 1)[0]).is_loopback for a in formed["listening"]), formed
    refused = run("192.0.2.1")  # TEST-NET-1: no address of this machine
    assert "cannot listen on 192.0.2.1" in refused["lost"] and "--local-addr" in refused["lost"], refused
