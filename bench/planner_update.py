"""What one planner update costs on the training state a run left, and whether float32 denormals slow it.

Loads a task's planner checkpoint (model, Adam moments, label buffer), counts its float32 denormals
(non-zero values under 1.18e-38, which x86 CPUs compute with a slow microcode path; they made a worker's
DDPG update ~45 % slower, bench/update_denormals.py), and times the same train steps on it and on a fresh
planner of the same shape fed the checkpoint's labels, with `torch.set_flush_denormal` off and on,
alternating, several rounds. Times are CPU time of this process (`time.process_time`), which a busy machine
moves less than wall time. Prints a markdown table for docs/results.md.

    python bench/planner_update.py results/group-FetchPush-v4-on-w50/g2-s1/planner/FetchPush-v4/planner.pt
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.update_denormals import denormals, print_times, time_flush_off_and_on  # noqa: E402  (shared with it)
from planner_service import checkpoint as ckpt  # noqa: E402
from planner_service.planner import PlannerSettings, TaskPlanner  # noqa: E402


@dataclass
class Args:
    checkpoint: tyro.conf.Positional[Path]
    """A task's planner checkpoint, <run>/planner/<task>/planner.pt."""
    rounds: int = 4
    """Rounds of (flush off, flush on); each times --steps train steps per planner."""
    steps: int = 300
    """Train steps per timing."""


def planner_tensors(p: TaskPlanner) -> dict[str, list[torch.Tensor]]:
    moments = [s[k] for s in p.optim.state.values() for k in ("exp_avg", "exp_avg_sq")]
    return {"weights": [q.detach() for q in p.model.parameters()], "Adam moments": moments}


def main(args: Args) -> None:
    torch.set_num_threads(1)
    state = ckpt.load(args.checkpoint)["planner"]
    settings = PlannerSettings(goal_dim=int(state["settings_goal_dim"]), k=int(state["settings_k"]))

    def make(fresh: bool) -> TaskPlanner:
        """A planner of the checkpoint's labels and normaliser; with its model and optimiser, or new ones."""
        p = TaskPlanner(settings)
        p.load_state_dict(state)
        if fresh:
            p.model = type(p.model)(settings.goal_dim, settings.hidden_size)
            p.optim = torch.optim.Adam(p.model.parameters(), lr=settings.lr, fused=True)
        return p

    late = make(fresh=False)
    print(f"checkpoint: {args.checkpoint} ({late.train_steps:,} train steps, {late.filled:,} label rows)\n")
    print("| tensors | denormal values | of |\n| --- | --- | --- |")
    for name, tensors in planner_tensors(late).items():
        n, total = denormals(tensors)
        print(f"| {name} | {n:,} ({n / total:.0%}) | {total:,} |")

    def steps_of(fresh: bool):
        p = make(fresh)  # every timing starts from the same state
        p.train_step()  # the optimiser's first-step setup is not an update's cost
        return lambda: [p.train_step() for _ in range(args.steps)]

    times = time_flush_off_and_on(
        {"fresh planner": lambda: steps_of(True), "the checkpoint's state": lambda: steps_of(False)},
        args.steps,
        args.rounds,
        clock=time.process_time,
    )
    print_times(times, "CPU ms per train step (median of rounds)", digits=2)


if __name__ == "__main__":
    main(tyro.cli(Args))
