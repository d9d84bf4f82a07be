"""What a training group spends in synchronisation (issue 25): short group runs, checkouts interleaved.

Runs `hp-run --workers G --planner off --epochs 1 --cycles C` (FetchPush-v4 by default) from each
checkout named by --root, alternating them for --rounds rounds so that both meet the same machine
load, and reads every member's `sync_share` (time in collectives, waiting included, over the
epoch's training time), its env steps/s and its critic loss (the same losses from two checkouts: the
same updates; a run without the planner is deterministic). `--root` of another
checkout (e.g. a `git worktree` of the commit before a change) gives a before/after in one command:

    python bench/group_sync.py --root . /tmp/hp-before --rounds 3

Prints a markdown table for docs/results.md and writes the rows as JSON to --out.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import tyro


@dataclass
class Args:
    root: list[Path] = field(default_factory=lambda: [Path(".")])
    """Checkouts to run hp-run from (each with the same .venv interpreter as this script)."""
    env: str = "FetchPush-v4"
    """Env id."""
    workers: int = 2
    """Members of the group."""
    cycles: int = 10
    """Cycles of the one epoch (each 2 rollouts of 50 steps and 40 updates per member)."""
    rounds: int = 3
    """Runs per checkout, interleaved."""
    seed: int = 0
    """Seed of every run (member i gets seed + i)."""
    out: Path | None = None
    """Where to write the rows as JSON (default: nowhere)."""


def one_run(root: Path, args: Args) -> dict:
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="hp-sync-") as tmp:
        run_dir = Path(tmp)
        subprocess.run(
            [
                sys.executable,
                "-m",
                "launcher",
                "--env",
                args.env,
                "--workers",
                str(args.workers),
                "--planner",
                "off",
                "--epochs",
                "1",
                "--cycles",
                str(args.cycles),
                "--seed",
                str(args.seed),
                "--port",
                "0",
                "--run-dir",
                str(run_dir),
                "--worker-args=--test-episodes 2 --no-tensorboard",
            ],
            cwd=root,
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        rows = [
            json.loads((d / "metrics.jsonl").read_text().splitlines()[-1]) for d in sorted(run_dir.glob("worker-*"))
        ]
    return {
        "root": str(root),
        "wall_s": time.monotonic() - started,
        "sync_share": [r["sync_share"] for r in rows],
        "env_steps_per_s": [r["env_steps_per_s"] for r in rows],
        "group_env_steps_per_s": rows[0].get("group_env_steps_per_s", float("nan")),
        "critic_loss": [r["critic_loss"] for r in rows],
    }


def main(args: Args) -> None:
    results = []
    for i in range(args.rounds):
        for root in args.root:
            r = one_run(root.resolve(), args)
            r["round"] = i
            results.append(r)
            print(
                f"round {i} {root}: sync {[f'{100 * s:.1f}%' for s in r['sync_share']]}, group "
                f"{r['group_env_steps_per_s']:.0f} env steps/s",
                flush=True,
            )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))
    print(
        f"\n`python bench/group_sync.py --root {' '.join(map(str, args.root))} --env {args.env} --workers "
        f"{args.workers} --cycles {args.cycles} --rounds {args.rounds}`\n"
    )
    print("| checkout | sync share, median of members x rounds | all (per run, members) | group env steps/s, median |")
    print("| --- | --- | --- | --- |")
    for root in args.root:
        mine = [r for r in results if r["root"] == str(root.resolve())]
        shares = [s for r in mine for s in r["sync_share"]]
        print(
            f"| {root} | {100 * statistics.median(shares):.1f} % | "
            f"{'; '.join(', '.join(f'{100 * s:.1f}' for s in r['sync_share']) for r in mine)} | "
            f"{statistics.median(r['group_env_steps_per_s'] for r in mine):.0f} |"
        )


if __name__ == "__main__":
    main(tyro.cli(Args))
