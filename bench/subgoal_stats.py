"""How far do the planner's subgoals reach, snapshot by snapshot? A table to go with Fig. 4.

For a fixed set of (start, goal) pairs from the task's resets, asks every snapshot (or
--every-nth) for its subgoals and reports each subgoal's mean distance from the start, the
share of subgoals that already count as reached at the start (within --subgoal-threshold of
it, the worker's switching radius, 2 x the success radius by default: the worker passes those
on its first steps without moving the object, so they guide nothing), and how far the last
subgoal is from the goal (the leg the agent must cover on the final goal alone).

    python bench/subgoal_stats.py --checkpoint-dir <run>/planner --task RestrictedFetchPush-v4
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro
from visualize_subgoals import load_planner, sample_pairs

from planner_service import checkpoint as ckpt


@dataclass
class Args:
    checkpoint_dir: Path
    """The planner's --checkpoint-dir (with <task>/snapshots from --keep-snapshots)."""
    task: str = "FetchPush-v4"
    """Task (env id); also samples the start/goal pairs."""
    pairs: int = 100
    """Start/goal pairs asked of every snapshot."""
    seed: int = 0
    """Seed of the env resets that give the pairs."""
    subgoal_threshold: float = 0.1
    """The worker's subgoal switching radius (its --subgoal-threshold)."""
    every_nth: int = 1
    """Report every n-th snapshot (the last one always)."""
    reverse_decoding: bool = False
    """Set if the planner was run with --reverse-decoding."""
    out: Path | None = None
    """Also write the rows as JSON here."""


def subgoal_reach(starts: np.ndarray, goals: np.ndarray, subgoals: np.ndarray, threshold: float) -> dict:
    """starts, goals (n, d); subgoals (n, k, d). Distances in the goal space's units."""
    from_start = np.linalg.norm(subgoals - starts[:, None], axis=-1)  # (n, k)
    return {
        "distance_from_start": from_start.mean(axis=0).tolist(),  # per subgoal, in order
        "passed_at_start": float((from_start <= threshold).mean()),
        "last_to_goal": float(np.linalg.norm(subgoals[:, -1] - goals, axis=-1).mean()),
        "start_to_goal": float(np.linalg.norm(goals - starts, axis=-1).mean()),
    }


def main(args: Args) -> list[dict]:
    snaps = ckpt.list_snapshots(args.checkpoint_dir, args.task)
    if not snaps:
        raise SystemExit(
            f"no snapshots under {args.checkpoint_dir}/{args.task}/snapshots (run hp-planner --keep-snapshots)"
        )
    picks = snaps[:: args.every_nth] + ([snaps[-1]] if (len(snaps) - 1) % args.every_nth else [])
    starts, goals = sample_pairs(args.task, args.pairs, args.seed)
    rows = []
    for path in picks:
        planner = load_planner(path, args.reverse_decoding)
        subgoals = np.stack([planner.plan(s, g)[0] for s, g in zip(starts, goals)])
        rows.append(
            {"train_steps": planner.train_steps, **subgoal_reach(starts, goals, subgoals, args.subgoal_threshold)}
        )
    print(
        f"{args.task}, {args.pairs} start/goal pairs, start to goal {rows[0]['start_to_goal'] * 100:.1f} cm on average\n"
    )
    print(
        f"| train steps | subgoal distance from the start, in order (cm) | subgoals within {args.subgoal_threshold * 100:.0f} cm "
        "of the start | last subgoal to the goal (cm) |"
    )
    print("| --- | --- | --- | --- |")
    for r in rows:
        dist = ", ".join(f"{d * 100:.1f}" for d in r["distance_from_start"])
        print(f"| {r['train_steps']:,} | {dist} | {r['passed_at_start']:.0%} | {r['last_to_goal'] * 100:.1f} |")
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
