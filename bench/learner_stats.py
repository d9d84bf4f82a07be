"""Q values and critic losses of two methods' training-group runs side by side, seed by seed, in windows of epochs
(member 0's metrics: every member holds the same weights). For a change to the learner that must not change
learning (e.g. bf16 against fp32): the Q values a critic settles on and its TD loss say more than success alone.

    python bench/learner_stats.py --method results/group-FetchPush-v4-off-bf16 \
        --control results/group-FetchPush-v4-off-epyc --seeds 0 1 --window 5 --label bf16 --control-label fp32
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from agent_worker.metrics import read_metrics


@dataclass
class Args:
    method: Path
    """bench_group.py output folder of the method."""
    control: Path
    """bench_group.py output folder of the control."""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """Seeds to pair."""
    group: int = 2
    """Group size (the g<group>-s<seed> folders)."""
    window: int = 5
    """Epochs per row."""
    label: str = "method"
    """The method's column name."""
    control_label: str = "control"
    """The control's column name."""


def rows_of(folder: Path, group: int, seed: int) -> list[dict]:
    return read_metrics(folder / f"g{group}-s{seed}" / "worker-0" / "metrics.jsonl")


def main(args: Args) -> None:
    a, c = args.label, args.control_label
    print(
        f"| seed | epochs | group episodes | Q {a} | Q {c} | critic loss {a} | critic loss {c} | test {a} | test {c} |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for seed in args.seeds:
        method, control = rows_of(args.method, args.group, seed), rows_of(args.control, args.group, seed)
        n = min(len(method), len(control))
        for start in range(0, n, args.window):  # the epochs both runs have
            end = min(start + args.window, n)
            m, k = method[start:end], control[start:end]

            def mean(rows: list[dict], key: str) -> float:
                return float(np.mean([r[key] for r in rows]))

            print(
                f"| {seed} | {start}-{start + len(m) - 1} | {m[-1]['group_episodes']:,} | {mean(m, 'q_mean'):.2f} | "
                f"{mean(k, 'q_mean'):.2f} | {mean(m, 'critic_loss'):.4f} | {mean(k, 'critic_loss'):.4f} | "
                f"{mean(m, 'group_test_success'):.2f} | {mean(k, 'group_test_success'):.2f} |"
            )


if __name__ == "__main__":
    main(tyro.cli(Args))
