"""Means per window of epochs of group runs, side by side per method: group test success (on the seed mean and per
seed), member 0's train success and, where the method planned, the subgoals it passed per episode.

    python bench/window_means.py --methods HER=results/group-AntMazeU-v5-off-g98-ant60 \
        "HP route=results/group-AntMazeU-v5-on-route-w50-g98-ant60" --seeds 0 1 2 --window 4

Reads <folder>/g<group>-s<seed>/worker-0/metrics.jsonl (bench_group's layout); prints a markdown table."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from agent_worker.metrics import read_metrics  # noqa: E402


@dataclass
class Args:
    methods: list[str]
    """LABEL=FOLDER per method, in the table's column order."""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    group: int = 2
    """Group size (the run folders are g<group>-s<seed>)."""
    window: int = 4
    """Epochs per window; a last, incomplete window is left out."""


def window_table(runs: dict[str, list[list[dict]]], window: int) -> str:
    """Markdown: per window of ``window`` epochs that every run of every method completed, each method's mean group
    test success over its seeds (each seed's in brackets), member 0's train success, and subgoals passed where the
    rows report them."""
    epochs = min(len(rows) for seeds in runs.values() for rows in seeds) // window * window
    head = ["episodes"]
    for label in runs:
        head += [f"{label}: test, mean of {len(runs[label])} seeds (per seed)", f"{label}: train"]
    planned = [label for label, seeds in runs.items() if all("subgoals_reached" in r for rows in seeds for r in rows)]
    head += [f"{label}: subgoals passed" for label in planned]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for w0 in range(0, epochs, window):
        some = next(iter(runs.values()))[0]
        first = some[w0 - 1]["group_episodes"] + 1 if w0 else 1
        cells = [f"{first:,}-{some[w0 + window - 1]['group_episodes']:,}"]
        for seeds in runs.values():
            test = [np.mean([r["group_test_success"] for r in rows[w0 : w0 + window]]) for rows in seeds]
            train = np.mean([r["train_success"] for rows in seeds for r in rows[w0 : w0 + window]])
            cells += [f"{np.mean(test):.3f} ({', '.join(f'{t:.3f}' for t in test)})", f"{train:.3f}"]
        for label in planned:
            cells.append(
                f"{np.mean([r['subgoals_reached'] for rows in runs[label] for r in rows[w0 : w0 + window]]):.2f}"
            )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(args: Args) -> None:
    runs = {}
    for spec in args.methods:
        label, folder = spec.split("=", 1)
        runs[label] = [
            read_metrics(Path(folder) / f"g{args.group}-s{seed}" / "worker-0" / "metrics.jsonl") for seed in args.seeds
        ]
    print(window_table(runs, args.window))


if __name__ == "__main__":
    main(tyro.cli(Args))
