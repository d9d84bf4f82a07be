"""--precision and --device: what auto picks, what is refused, that bf16 learns what fp32 learns on the same batch,
and that checkpoints and group state load whatever device wrote them."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import serialization

from agent_worker import checkpoint
from agent_worker.config import WorkerConfig
from agent_worker.ddpg import DDPGAgent, DDPGHyperParams
from agent_worker.group import state_from_bytes
from agent_worker.loop import Worker
from hp_common import accel
from hp_common.accel import (
    Compute,
    UnsupportedCompute,
    distributed_backend,
    resolve_compute,
)
from planner_service import checkpoint as planner_checkpoint
from planner_service.planner import PlannerSettings, TaskPlanner

BF16 = Compute(
    "cpu", "bf16", "test"
)  # autocast runs on any CPU (emulated where it lacks bf16): the numbers are the same
FP32 = Compute("cpu", "fp32", "test")


# ---- what auto picks ------------------------------------------------------------------------------
def cpu_reports(monkeypatch, avx512_bf16: bool, amx: bool = False) -> None:
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)


def test_auto_is_fp32_and_bf16_is_refused_on_a_cpu_without_native_bf16(monkeypatch):
    cpu_reports(monkeypatch, avx512_bf16=False)
    chosen = resolve_compute("cpu", "auto")
    assert (chosen.device, chosen.precision) == ("cpu", "fp32")
    assert "neither avx512_bf16 nor amx" in chosen.reason
    with pytest.raises(UnsupportedCompute, match="emulated, which is slower than fp32"):
        resolve_compute("cpu", "bf16")
    assert resolve_compute("cpu", "fp32").precision == "fp32"


@pytest.mark.parametrize("avx512_bf16, amx", [(True, False), (False, True)])
def test_auto_is_bf16_on_a_cpu_with_avx512_bf16_or_amx(monkeypatch, avx512_bf16, amx):
    cpu_reports(monkeypatch, avx512_bf16, amx)
    assert resolve_compute("cpu", "auto").precision == "bf16"
    assert resolve_compute("cpu", "bf16").precision == "bf16"
    assert resolve_compute("cpu", "fp32").precision == "fp32"  # asked for: never overridden


@pytest.mark.parametrize(
    "flags, native",
    [
        ("fpu sse avx512f avx512_bf16 avx512_vnni", True),
        ("fpu sse avx512f amx_tile amx_bf16", True),
        ("fpu sse avx2 avx512f avx512_vnni", False),
    ],
)
def test_without_torch_checks_proc_cpuinfo_flags_decide(monkeypatch, tmp_path, flags, native):
    for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
        monkeypatch.delattr(torch.cpu, name, raising=False)
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(f"processor\t: 0\nmodel name\t: Some CPU\nflags\t\t: {flags}\n\nprocessor\t: 1\n")
    monkeypatch.setattr(accel, "CPUINFO", cpuinfo)
    assert accel.cpu_native_bf16()[0] is native
    assert resolve_compute("cpu", "auto").precision == ("bf16" if native else "fp32")


def test_a_gpu_that_is_not_there_is_refused_and_groups_pick_their_backend(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(UnsupportedCompute, match="sees no CUDA GPU"):
        resolve_compute("cuda", "auto")
    assert resolve_compute("auto", "fp32").device == "cpu"
    assert distributed_backend("cpu") == "gloo"
    assert distributed_backend("cuda:1") == "cpu:gloo,cuda:nccl"


def test_hp_worker_refuses_bf16_on_such_a_cpu_with_one_line(monkeypatch, tmp_path, capsys):
    from agent_worker.__main__ import main

    cpu_reports(monkeypatch, avx512_bf16=False)
    with pytest.raises(SystemExit) as exc:
        main(["--env", "FetchReach-v4", "--precision", "bf16", "--run-dir", str(tmp_path / "run"), "--epochs", "1"])
    assert exc.value.code == 2
    assert "hp-worker: --precision bf16" in capsys.readouterr().err


def test_hp_planner_refuses_bf16_on_such_a_cpu_with_one_line(monkeypatch, capsys):
    from planner_service.__main__ import parse_args

    cpu_reports(monkeypatch, avx512_bf16=False)
    with pytest.raises(SystemExit) as exc:
        parse_args(["--precision", "bf16"])
    assert exc.value.code == 2
    assert "hp-planner: --precision bf16" in capsys.readouterr().err
    assert parse_args(["--precision", "fp32", "--device", "cpu"]).precision.value == "fp32"


# ---- bf16 learns what fp32 learns -----------------------------------------------------------------
def fetch_like_agent(compute: Compute) -> DDPGAgent:
    """FetchPush's sizes (25-D observations, 3-D goals, 4-D actions), the reference networks, one seed."""
    torch.manual_seed(0)
    agent = DDPGAgent(25, 3, 4, 1.0, DDPGHyperParams(gamma=0.98), compute=compute)
    rng = np.random.default_rng(1)
    agent.update_normalizers(
        rng.normal(size=(1000, 25)).astype(np.float32), rng.normal(size=(1000, 3)).astype(np.float32)
    )
    return agent


def fetch_like_batch(n: int = 256) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(2)
    return {
        "obs": rng.normal(size=(n, 25)).astype(np.float32),
        "next_obs": rng.normal(size=(n, 25)).astype(np.float32),
        "goals": rng.normal(size=(n, 3)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, 4)).astype(np.float32),
        "rewards": -(rng.random(n) < 0.8).astype(np.float32),
    }


def test_bf16_and_fp32_updates_agree_on_the_same_batch():
    """Tolerance: 1 % of the critic and actor losses and 0.005 of mean Q, at the first update and after 10 on the
    same batch (measured here: at most 0.12 % and 0.0005)."""
    fp32, bf16 = fetch_like_agent(FP32), fetch_like_agent(BF16)
    batch = fetch_like_batch()
    for step in range(10):
        a, b = fp32.update(batch), bf16.update(batch)
        if step in (0, 9):
            assert b["critic_loss"] == pytest.approx(a["critic_loss"], rel=1e-2)
            assert b["actor_loss"] == pytest.approx(a["actor_loss"], rel=1e-2)
            assert b["q_mean"] == pytest.approx(a["q_mean"], abs=5e-3)
    assert a != b  # bf16 did run: the same numbers to the last bit would mean autocast was off
    # Master weights and Adam's moments stay float32.
    for p in (*bf16.actor.parameters(), *bf16.critic.parameters()):
        assert p.dtype == torch.float32
    for state in (*bf16.actor_opt.state.values(), *bf16.critic_opt.state.values()):
        assert state["exp_avg"].dtype == state["exp_avg_sq"].dtype == torch.float32


def test_bf16_q_values_and_actions_are_float32():
    """The output layers run outside autocast: Q values (and so TD targets) and actions are never rounded to bf16."""
    agent = fetch_like_agent(BF16)
    x = agent.preprocess(fetch_like_batch()["obs"], fetch_like_batch()["goals"])
    with agent.compute.autocast():
        pi = agent.actor(x)
        q = agent.critic(x, pi)
        hidden = agent.critic.net[0](torch.cat([x, pi], -1))
    assert pi.dtype == q.dtype == torch.float32
    assert hidden.dtype == torch.bfloat16  # while the hidden layers do run in bf16


def test_planner_bf16_and_fp32_train_steps_agree():
    def planner(precision: str) -> TaskPlanner:
        p = TaskPlanner(PlannerSettings(goal_dim=3, precision=precision, device="cpu"))
        rng = np.random.default_rng(0)
        p.add_rows(rng.normal(size=(500, p.s.k + 2, 3)).astype(np.float32), np.ones(500, np.float32), 0)
        return p

    fp32, bf16 = planner("fp32"), planner("bf16")
    losses = [(fp32.train_step(), bf16.train_step()) for _ in range(20)]
    for a, b in (losses[0], losses[-1]):
        assert b == pytest.approx(a, rel=2e-2, abs=2e-2)
    assert losses[-1][0] != losses[-1][1]  # the LSTMs' matmuls did run in bf16
    assert all(p.dtype == torch.float32 for p in bf16.model.parameters())


# ---- checkpoints and group state load whatever device wrote them ----------------------------------
@contextlib.contextmanager
def tagged_as_cuda():
    """torch.save writes every CPU tensor as if it lived on cuda:0 (what a GPU run's checkpoint holds). Loading such
    a file without map_location on a machine without a GPU fails."""
    registry = serialization._package_registry
    saved = list(registry)
    registry.insert(0, (0, lambda obj: "cuda:0" if obj.device.type == "cpu" else None, lambda obj, location: None))
    registry.sort(key=lambda entry: entry[0])
    try:
        yield
    finally:
        registry[:] = saved


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks loading a GPU checkpoint where there is no GPU")
def test_tagging_makes_a_file_that_needs_map_location():
    buf = io.BytesIO()
    with tagged_as_cuda():
        torch.save({"w": torch.ones(2)}, buf)
    with pytest.raises(RuntimeError, match="CUDA"):
        torch.load(io.BytesIO(buf.getvalue()), weights_only=True)
    assert state_from_bytes(buf.getvalue())["w"].device.type == "cpu"  # what a group's joiner reads


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks loading a GPU checkpoint where there is no GPU")
def test_a_worker_checkpoint_written_on_a_gpu_resumes_on_the_cpu_in_another_precision(tmp_path: Path):
    config = WorkerConfig(
        env="FetchReach-v4",
        epochs=1,
        cycles=2,
        updates=2,
        batch_size=16,
        test_episodes=2,
        tensorboard=False,
        progress=False,
        buffer_size=5000,
    )
    trained = Worker(config, compute=FP32)
    trained.train_epoch()
    with tagged_as_cuda():
        trained.save(tmp_path / "ckpt")
    resumed = Worker(config, compute=BF16)
    resumed.restore(tmp_path / "ckpt")
    for a, b in zip(trained.agent.critic.parameters(), resumed.agent.critic.parameters()):
        assert b.device.type == "cpu"
        torch.testing.assert_close(a, b)
    for state in resumed.agent.critic_opt.state.values():
        assert state["exp_avg"].device.type == "cpu"
    assert np.isfinite(resumed.agent.update(resumed.buffer.sample(16))["critic_loss"])  # and trains on
    assert checkpoint.load_policy(tmp_path / "ckpt")["actor"]["net.0.weight"].device.type == "cpu"


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks loading a GPU checkpoint where there is no GPU")
def test_a_planner_checkpoint_written_on_a_gpu_loads_on_the_cpu(tmp_path: Path):
    p = TaskPlanner(PlannerSettings(goal_dim=3, precision="bf16", device="cpu"))
    p.add_rows(np.random.default_rng(0).normal(size=(50, p.s.k + 2, 3)).astype(np.float32), np.ones(50, np.float32), 0)
    p.train_step()
    with tagged_as_cuda():
        path = planner_checkpoint.save(tmp_path, "FetchPush-v4", {"planner": p.state_dict()})
    restored = TaskPlanner(PlannerSettings(goal_dim=3, precision="fp32", device="cpu"))
    restored.load_state_dict(planner_checkpoint.load(path)["planner"])
    assert restored.train_steps == 1
    assert np.isfinite(restored.train_step())


def test_hp_run_passes_precision_and_device_to_every_worker_and_the_planner(tmp_path: Path):
    from launcher.hp_run import parse_args, planner_command, worker_command

    c = parse_args(["--env", "FetchPush-v4", "--precision", "fp32", "--device", "cpu"])
    for argv in (
        worker_command(c, 1, "tcp/127.0.0.1:1", tmp_path, rendezvous_port=2),
        planner_command(c, "tcp/127.0.0.1:1", tmp_path),
    ):
        assert argv[argv.index("--precision") + 1] == "fp32" and argv[argv.index("--device") + 1] == "cpu"
    c = parse_args(["--env", "FetchPush-v4"])
    assert (c.worker.config.precision.value, c.planner.config.precision.value) == ("auto", "auto")
    c = parse_args(["--env", "FetchPush-v4", "--worker.precision", "bf16"])  # a section's own flag, for it alone
    assert (c.worker.config.precision.value, c.planner.config.precision.value) == ("bf16", "auto")


def test_the_planner_service_gives_each_task_the_resolved_precision_and_device(monkeypatch):
    from hp_common.accel import Precision
    from planner_service.config import PlannerServiceConfig
    from planner_service.service import PlannerService

    for native in (False, True):  # auto keeps fp32 on a bf16 CPU too: the planner's bf16 step is no faster
        cpu_reports(monkeypatch, avx512_bf16=native)
        s = PlannerService(PlannerServiceConfig(trainer="thread"))._settings("FetchPush-v4", 3)
        assert (s.precision, s.device) == ("fp32", "cpu")
    s = PlannerService(PlannerServiceConfig(trainer="thread", precision=Precision.BF16))._settings("FetchPush-v4", 3)
    assert s.precision == "bf16"


def test_the_workers_auto_picks_bf16_on_a_bf16_cpu_and_fp32_elsewhere(monkeypatch):
    from agent_worker import loop

    # docs/results.md, "The learner in bf16 on an AVX512-BF16 CPU": FetchPush groups learned within noise of fp32.
    cpu_reports(monkeypatch, avx512_bf16=True)
    assert loop.resolve_learner(WorkerConfig()).precision == "bf16"
    assert loop.resolve_learner(WorkerConfig(precision="fp32")).precision == "fp32"
    cpu_reports(monkeypatch, avx512_bf16=False)
    assert loop.resolve_learner(WorkerConfig()).precision == "fp32"
    # The hook a learner whose bf16 step is no faster uses: auto then keeps fp32 and says why.
    monkeypatch.setattr(loop, "AUTO_KEEPS_FP32", "measured no faster")
    cpu_reports(monkeypatch, avx512_bf16=True)
    compute = loop.resolve_learner(WorkerConfig())
    assert compute.precision == "fp32" and "measured no faster" in compute.reason
