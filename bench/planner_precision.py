"""The planner's train steps per second, fp32 against bf16 (hp-planner --precision), in one process.

A task's planner (FetchPush's 3-D goals, k = 4, batch 128, the LSTMs of 64 units: hp-planner's defaults) with
its buffer filled with label rows, trained for --steps steps per timing, fp32 and bf16 alternating for
--rounds rounds so both see the same load. Times are CPU time of this process (`time.process_time`), which a
busy machine moves less than wall time. Prints a markdown table for docs/results.md.

    python bench/planner_precision.py --rounds 5 --steps 300
"""

from __future__ import annotations

import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hp_common.accel import resolve_compute
from planner_service.planner import PlannerSettings, TaskPlanner


@dataclass
class Args:
    rounds: int = 5
    """Rounds of (fp32, bf16)."""
    steps: int = 300
    """Train steps per timing."""
    goal_dim: int = 3
    """Goal size (3: Fetch)."""
    rows: int = 5000
    """Label rows in the planner's buffer."""


def make_planner(args: Args, precision: str) -> TaskPlanner:
    compute = resolve_compute("cpu", precision)
    p = TaskPlanner(PlannerSettings(goal_dim=args.goal_dim, precision=compute.precision, device=compute.device))
    rng = np.random.default_rng(0)
    # Straight-ish paths with noise: start, goal, k waypoints between them (the shapes are what the time depends on).
    start, goal = rng.normal(size=(args.rows, 1, args.goal_dim)), rng.normal(size=(args.rows, 1, args.goal_dim))
    frac = np.linspace(0, 1, p.s.k + 2)[1:-1][None, :, None]
    way = start + frac * (goal - start) + 0.05 * rng.normal(size=(args.rows, p.s.k, args.goal_dim))
    rows = np.concatenate([start, goal, way], axis=1).astype(np.float32)
    p.add_rows(rows, np.ones(args.rows, np.float32), 0)
    p.train_step()  # the optimiser's first-step setup is not a step's cost
    return p


def main(args: Args) -> None:
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    planners = {precision: make_planner(args, precision) for precision in ("fp32", "bf16")}
    times: dict[str, list[float]] = {k: [] for k in planners}
    losses: dict[str, float] = {}
    for _ in range(args.rounds):
        for precision, p in planners.items():
            t0 = time.process_time()
            for _ in range(args.steps):
                loss = p.train_step()
            times[precision].append((time.process_time() - t0) / args.steps)
            losses[precision] = loss
    print(
        f"planner train step, goal_dim {args.goal_dim}, k {planners['fp32'].s.k}, batch {planners['fp32'].s.batch_size}, "
        f"hidden {planners['fp32'].s.hidden_size}; {args.rounds} rounds of {args.steps} steps each\n"
    )
    print("| precision | CPU ms per train step (median of rounds) | train steps/s | loss after the last round |")
    print("| --- | --- | --- | --- |")
    for precision, ts in times.items():
        med = statistics.median(ts)
        print(
            f"| {precision} | {1000 * med:.2f} (rounds {1000 * min(ts):.2f}-{1000 * max(ts):.2f}) | {1 / med:.0f} | "
            f"{losses[precision]:.3f} |"
        )


if __name__ == "__main__":
    main(tyro.cli(Args))
