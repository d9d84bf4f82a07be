"""Benchmark of the DDPG+HER worker alone (issue 2): learning curve and throughput.

Runs `hp-worker` once per seed (in parallel processes, one core each), then aggregates
test success per epoch into a PNG and a markdown table: episodes to reach 0.5 and 0.9 test
success, final success, and training throughput (env steps/s including the updates).

    python bench/bench_worker.py --env FetchPush-v4 --seeds 0 1 2 --epochs 100 --parallel 2
    python bench/bench_worker.py --aggregate-only --out results/worker-FetchPush-v4

Running the same command again resumes unfinished runs from their checkpoints (replay
buffer included) and extends finished ones when --epochs is raised.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from curves import aggregate_runs, write_report  # noqa: E402


@dataclass
class Args:
    env: str = "FetchPush-v4"
    """Env id to train on."""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """One run per seed."""
    epochs: int = 100
    """Epochs per run (one epoch = cycles x rollouts episodes)."""
    cycles: int = 50
    """Cycles per epoch."""
    parallel: int = 2
    """Runs at once (one core each)."""
    out: Path | None = None
    """Output folder (default runs/worker-<env>; git ignores runs/)."""
    aggregate_only: bool = False
    """Only re-aggregate the runs already in --out."""
    extra: list[str] = field(default_factory=list)
    """Extra flags passed to every hp-worker."""


def main(args: Args) -> None:
    out = args.out or Path("runs") / f"worker-{args.env}"
    out.mkdir(parents=True, exist_ok=True)
    if not args.aggregate_only:
        pending = list(args.seeds)
        running: list[subprocess.Popen] = []
        while pending or running:
            while pending and len(running) < args.parallel:
                seed = pending.pop(0)
                # Checkpoints keep the replay buffer, so an interrupted run resumes exactly
                # where it stopped when the same command is run again.
                cmd = [
                    sys.executable,
                    "-m",
                    "agent_worker",
                    "--env",
                    args.env,
                    "--seed",
                    str(seed),
                    "--epochs",
                    str(args.epochs),
                    "--cycles",
                    str(args.cycles),
                    "--no-progress",
                    "--run-dir",
                    str(out / f"seed{seed}"),
                    *args.extra,
                ]
                print("running:", " ".join(cmd), flush=True)
                running.append(
                    subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(out / f"seed{seed}.log", "a"))
                )
            running[0].wait()
            running = [p for p in running if p.poll() is None]
    runs = {"HER": sorted(out.glob("seed*/metrics.jsonl"))}
    summary = aggregate_runs(runs)
    write_report(summary, out, title=f"DDPG+HER worker on {args.env}")
    print((out / "report.md").read_text())


if __name__ == "__main__":
    main(tyro.cli(Args))
