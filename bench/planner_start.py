"""When would the planner start? Qualified episodes over a HER run, read back from its replay.

The planner learns only from "qualified" episodes (the achieved goal moved more than
2 x distance_threshold from its start) and plans only after --warmup-episodes of them. Until
then an HP worker acts on the final goal, and its training is the HER run of the same seed
step for step (a worker whose queries get no plan follows the `--planner off` code path). So a
HER run's replay tells, without running HP at all, at which episode an HP run of the same
seed would get its first plan for any warm-up: the episode of its W-th qualified episode.

Reads <run>/checkpoint/replay.npz (bench_worker.py keeps the replay in its checkpoints), which
holds every episode in order as long as the run fitted in the buffer. A training group's run
directory (bench_group.py: <run>/worker-<rank>/checkpoint) is read as one stream: the members play
their episodes in lockstep (one update needs all of them), so the planner gets episode j of every
member before episode j + 1 of any, and "episodes" counts them over all members.

    python bench/planner_start.py results/worker-FetchPush-v4/seed* --warmups 20 50 100 200 500
    python bench/planner_start.py results/group-FetchPush-v4-off/g2-s*
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro

from agent_worker.checkpoint import load_replay
from hp_common.goal_geometry import GoalGeometry, moved


@dataclass
class Args:
    runs: tyro.conf.Positional[list[Path]]
    """Run directories: a lone worker's (with checkpoint/replay.npz) or a group's (worker-<rank>/checkpoint)."""
    warmups: list[int] = field(default_factory=lambda: [20, 50, 100, 200, 500])
    """Warm-ups (qualified episodes) to report the planner's start for."""
    distance_threshold: float = 0.05
    """The task's success radius (0.05 for every Fetch task)."""
    qualify_factor: float = 2.0
    """As the planner's --qualify-factor: qualified = moved more than this x distance_threshold."""
    window: int = 1000
    """Episodes per row of the qualified-rate table."""
    out: Path | None = None
    """Also write the figures as JSON here."""


def episodes_in_order(replay: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Achieved goals and lengths of every episode the run played, oldest first.
    Refuses a replay that has wrapped, because its first episodes are gone."""
    gone, rows = kept_episodes_in_order(replay)
    if gone:
        raise ValueError(
            f"the replay wrapped ({gone + len(rows)} episodes played, {len(rows)} kept): its first episodes are gone"
        )
    return replay["achieved_goals"][rows], replay["lengths"][rows]


def kept_episodes_in_order(replay: dict[str, np.ndarray]) -> tuple[int, np.ndarray]:
    """The rows of the episodes a replay still holds, oldest first, and how many episodes the run played
    before the oldest of them (0 unless the replay wrapped: its ring then continues at next_row)."""
    next_row, n_episodes, episodes_stored = (int(x) for x in replay["counters"])
    rows = np.arange(n_episodes)
    return episodes_stored - n_episodes, (np.roll(rows, -next_row) if episodes_stored > n_episodes else rows)


def qualified_flags(
    achieved_goals: np.ndarray, lengths: np.ndarray, distance_threshold: float, factor: float = 2.0
) -> np.ndarray:
    return np.array(
        [
            moved(ag[: n + 1], GoalGeometry(ag.shape[1], distance_threshold), factor)
            for ag, n in zip(achieved_goals, lengths)
        ]
    )


def planner_start_episode(qualified: np.ndarray, warmup: int) -> int | None:
    """The number of episodes played when the warmup-th qualified episode arrives (None: never)."""
    hits = np.flatnonzero(qualified)
    return int(hits[warmup - 1]) + 1 if len(hits) >= warmup else None


def interleave_members(per_member: list[np.ndarray]) -> np.ndarray:
    """One group's qualified flags in the order the planner gets them: episode j of every member (in rank
    order), then episode j + 1. Members that stopped at different episode counts keep their own tails."""
    n = max(len(f) for f in per_member)
    slots = np.full((n, len(per_member)), -1, dtype=np.int8)
    for rank, flags in enumerate(per_member):
        slots[: len(flags), rank] = flags
    flat = slots.reshape(-1)
    return flat[flat >= 0].astype(bool)


def run_qualified(run: Path, distance_threshold: float, factor: float) -> np.ndarray:
    members = sorted(run.glob("worker-*/checkpoint"), key=lambda p: int(p.parent.name.rsplit("-", 1)[1]))
    per_member = []
    for checkpoint in [run / "checkpoint"] if (run / "checkpoint").is_dir() else members:
        replay = load_replay(checkpoint)
        if replay is None:
            raise SystemExit(f"{checkpoint}: no replay.npz")
        ag, lengths = episodes_in_order(replay)
        per_member.append(qualified_flags(ag, lengths, distance_threshold, factor))
    if not per_member:
        raise SystemExit(f"{run}: neither checkpoint/ nor worker-<rank>/checkpoint/")
    return per_member[0] if len(per_member) == 1 else interleave_members(per_member)


def main(args: Args) -> dict:
    report = {}
    for run in args.runs:
        qualified = run_qualified(run, args.distance_threshold, args.qualify_factor)
        report[str(run)] = {
            "episodes": len(qualified),
            "qualified": int(qualified.sum()),
            "start_episode": {w: planner_start_episode(qualified, w) for w in args.warmups},
            "qualified_per_window": [
                int(qualified[i : i + args.window].sum()) for i in range(0, len(qualified), args.window)
            ],
        }
    head = "| run | episodes | qualified | " + " | ".join(f"start, W={w}" for w in args.warmups) + " |"
    print(head + "\n|" + " --- |" * (3 + len(args.warmups)))
    for run, r in report.items():
        starts = " | ".join("never" if s is None else f"{s:,}" for s in r["start_episode"].values())
        print(f"| {run} | {r['episodes']:,} | {r['qualified']:,} | {starts} |")
    print(f"\nqualified episodes per {args.window} episodes:")
    for run, r in report.items():
        print(f"  {run}: {r['qualified_per_window']}")
    if args.out is not None:
        args.out.write_text(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main(tyro.cli(Args))
