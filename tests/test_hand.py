"""A Shadow Hand task through hp-run with the planner on: its worker declares the Hand's geometry (0.01 m,
0.1 rad), the planner qualifies its episodes by position or orientation, plans with k = 2 (hp-run's default
for Hand) and the worker follows the plans; the planner's plans are unit quaternions with w >= 0."""

import subprocess
import sys

import numpy as np
import pytest

from agent_worker.metrics import read_metrics
from planner_service import checkpoint as ckpt
from planner_service.planner import PlannerSettings, TaskPlanner

TASK = "HandManipulateBlockRotateZ-v1"


@pytest.mark.timeout(600)
def test_a_hand_run_through_hp_run_qualifies_by_orientation_and_plans_quaternions(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "launcher",
            "--env",
            TASK,
            "--workers",
            "1",
            "--planner",
            "on",
            "--epochs",
            "2",
            "--cycles",
            "3",
            "--warmup-episodes",
            "5",
            "--port",
            "0",
            "--run-dir",
            str(tmp_path),
            "--worker-args=--test-episodes 2 --updates 10 --no-tensorboard",
            "--planner-args=--min-train-steps 20",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=540,
    )
    assert proc.returncode == 0, proc.stdout[-3000:]
    log = (tmp_path / "planner" / "planner.log").read_text()
    assert (
        f"new task {TASK}: goal size 7, k 2, distance threshold 0.01, rotation threshold 0.1 rad, from the "
        f"known-env table"
    ) in log
    rows = read_metrics(tmp_path / "worker-0" / "metrics.jsonl")
    assert [r["episodes"] for r in rows] == [6, 12]
    assert rows[-1]["plan_share"] > 0  # plans arrived and were followed

    state = ckpt.load(tmp_path / "planner" / TASK / ckpt.FILE_NAME)["planner"]
    planner = TaskPlanner(
        PlannerSettings(
            goal_dim=7, k=2, warmup_episodes=0, min_train_steps=0, distance_threshold=0.01, rotation_threshold=0.1
        )
    )
    planner.load_state_dict(state)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.standard_normal((2, 4))
        start, goal = (np.concatenate([[1.0, 0.87, 0.17], qi / np.linalg.norm(qi)]) for qi in q)
        subgoals, _ = planner.plan(start, goal)
        assert subgoals.shape == (2, 7)
        assert np.allclose(np.linalg.norm(subgoals[:, 3:], axis=1), 1.0, atol=1e-5) and np.all(subgoals[:, 3] >= 0)
