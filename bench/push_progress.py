"""Where did the achieved goal go (the block a push run pushed, the ant of a maze run)? Read back from a
run's replay, per window of episodes.

Test success says only whether a goal was reached. On a restricted push task or an ant maze, where no
run may reach one for thousands of episodes, this shows what happened meanwhile: how often the
achieved goal moved far (> --far-m from its start), which share of those moves went towards the
episode's goal rather than away from it, and how much nearer to the goal it got (its start-to-goal
distance minus its closest approach, best and 90th percentile).

Reads <run>/checkpoint/replay.npz of a worker (bench_worker.py or experiments.py run dirs; of a replay
that wrapped, the episodes it still holds);
the goal of each episode is the stored desired goal, which is the task's goal only for workers
run with the default `--stored-goal final`; runs that stored the pursued subgoal are refused.

    python bench/push_progress.py results/experiments/RestrictedFetchPush-v4/*/seed0/worker-0
    python bench/push_progress.py results/experiments/AntMazeU-v5/*/seed0/worker-0 --far-m 1.0 --window 400
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro
from planner_start import kept_episodes_in_order

from agent_worker.checkpoint import load_replay


@dataclass
class Args:
    runs: tyro.conf.Positional[list[Path]]
    """Worker run directories (each with checkpoint/replay.npz)."""
    far_m: float = 0.10
    """A move counts as far when the achieved goal ends more than this many metres from its start."""
    window: int = 1000
    """Episodes per row."""
    out: Path | None = None
    """Also write the rows as JSON here."""


def push_progress(achieved_goals: np.ndarray, lengths: np.ndarray, goals: np.ndarray, far_m: float) -> dict[str, float]:
    """achieved_goals (n, T+1, d) padded past each length, lengths (n,), goals (n, d): any goal of positions (d = 3
    for Fetch, 2 for a maze)."""
    n = len(lengths)
    steps = np.arange(achieved_goals.shape[1])[None, :] <= lengths[:, None]  # (n, T+1) real steps
    start = achieved_goals[:, 0]
    final = achieved_goals[np.arange(n), lengths]
    moved = final - start
    far = np.linalg.norm(moved, axis=1) > far_m
    to_goal = goals - start
    towards = np.einsum("ij,ij->i", moved, to_goal) > 0
    distance = np.where(steps, np.linalg.norm(achieved_goals - goals[:, None], axis=2), np.inf)
    progress = np.linalg.norm(to_goal, axis=1) - distance.min(axis=1)
    return {
        "episodes": int(n),
        "far_pushes": int(far.sum()),
        "far_towards_goal": float(towards[far].mean()) if far.any() else float("nan"),
        "progress_p90_m": float(np.percentile(progress, 90)),
        "progress_best_m": float(progress.max()),
    }


def main(args: Args) -> dict[str, list[dict]]:
    report = {}
    for run in args.runs:
        config = run / "config.json"
        if config.is_file() and json.loads(config.read_text()).get("stored_goal", "final") != "final":
            raise SystemExit(f"{run}: its transitions store the pursued subgoal, not the task's goal")
        replay = load_replay(run / "checkpoint")
        if replay is None:
            raise SystemExit(f"{run}: no checkpoint/replay.npz")
        gone, kept = kept_episodes_in_order(replay)
        ag, lengths, goals = replay["achieved_goals"][kept], replay["lengths"][kept], replay["desired_goals"][kept, 0]
        rows = []
        for first in range(0, len(lengths), args.window):
            window = slice(first, first + args.window)
            rows.append(
                {
                    "first_episode": gone + first + 1,
                    **push_progress(ag[window], lengths[window], goals[window], args.far_m),
                }
            )
        report[str(run)] = rows
        print(f"\n{run}\n")
        if gone:
            print(f"(the replay wrapped: its first {gone:,} episodes are gone)\n")
        print(
            f"| episodes | moves > {args.far_m * 100:.0f} cm | of which towards the goal | "
            "approach to the goal, p90 / best (cm) |"
        )
        print("| --- | --- | --- | --- |")
        for r in rows:
            share = "-" if np.isnan(r["far_towards_goal"]) else f"{r['far_towards_goal']:.0%}"
            print(
                f"| {r['first_episode']:,}-{r['first_episode'] + r['episodes'] - 1:,} | {r['far_pushes']} | {share} | "
                f"{r['progress_p90_m'] * 100:.1f} / {r['progress_best_m'] * 100:.1f} |"
            )
    if args.out:
        args.out.write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main(tyro.cli(Args))
