"""Small real checkpoints for the tests of hindsight_planner: a FetchReach worker trained for one tiny epoch, and
a FetchReach planner trained by a real (in-process) planner service, as `make run` leaves them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from conftest import wait_for

TASK = "FetchReach-v4"


def train_worker(run_dir: Path, epochs: int = 1) -> Path:
    """hp-worker on FetchReach, tiny: returns its checkpoint directory (run_dir/checkpoint)."""
    from agent_worker.__main__ import run
    from agent_worker.config import WorkerConfig
    from agent_worker.ddpg import DDPGHyperParams

    run(
        WorkerConfig(
            env=TASK,
            epochs=epochs,
            cycles=2,
            updates=5,
            batch_size=32,
            test_episodes=2,
            progress=False,
            tensorboard=False,
            ddpg=DDPGHyperParams(hidden=32),
            buffer_size=10_000,
            run_dir=run_dir,
        )
    )
    return run_dir / "checkpoint"


def planner_config(port: int, checkpoint_dir: Path, **planner_fields):
    from planner_service.config import PlannerServiceConfig
    from planner_service.planner import PlannerHyperParams
    from protocol.zenoh_config import ZenohSettings

    planner = dict(warmup_episodes=5, updates_per_episode=4, batch_size=32, min_train_steps=1, reverse_decoding=True)
    planner.update(planner_fields)
    return PlannerServiceConfig(
        zenoh=ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"]),
        planner=PlannerHyperParams(**planner),
        checkpoint_dir=str(checkpoint_dir),
        trainer="thread",
        repair_interval_s=0.3,
        checkpoint_every=10_000,
        tensorboard=False,
    )


def reach_episode(rng: np.random.Generator, steps: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """A gripper path from near FetchReach's start to a goal of its goal box, with a bend (achieved goals, goal)."""
    start = np.array([1.34, 0.75, 0.53]) + rng.uniform(-0.02, 0.02, 3)
    goal = start + rng.uniform(-0.15, 0.15, 3)
    bend = (start + goal) / 2 + np.array([0.0, 0.0, 0.05])
    t = np.linspace(0.0, 1.0, steps + 1)[:, None]
    path = np.where(t < 0.5, start + (bend - start) * 2 * t, bend + (goal - bend) * (2 * t - 1))
    return path.astype(np.float32), goal.astype(np.float32)


def train_planner(port: int, checkpoint_dir: Path, session_factory, episodes: int = 40) -> dict:
    """A planner service trained on `episodes` FetchReach episodes, stopped (which checkpoints it): returns its
    status of the task."""
    from planner_service.service import PlannerService
    from protocol.client import PlannerClient

    with PlannerService(planner_config(port, checkpoint_dir)) as svc:
        client = PlannerClient(session_factory(port), TASK, worker_id="w0", timeout_s=1.0)
        rng = np.random.default_rng(0)
        for _ in range(episodes):
            path, goal = reach_episode(rng)
            client.publish_episode(path, goal, True, distance_threshold=0.05)

        def stats() -> dict:
            return svc.tasks[TASK].stats() if TASK in svc.tasks else {}

        assert wait_for(
            lambda: (
                stats().get("episodes_received") == episodes
                and stats().get("pending_updates") == 0
                and stats().get("model_version") == stats().get("train_steps")
            ),
            60,
        ), stats()
        client.close()
        return stats()
