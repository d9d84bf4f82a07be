"""`hp-eval`: evaluate a worker checkpoint offline, with the subgoals of a planner checkpoint, no Zenoh.

It takes the flags of `hp-worker eval` and --planner-checkpoint. It lives here, above both sides: agent_worker
never imports planner_service, so its evaluate takes any object with `plan_many` (a SubgoalSource), and this
command builds one from the planner's checkpoint (hindsight_planner.load_planner) and hands it over."""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import tyro

from agent_worker.__main__ import CLI_STYLE, EvalConfig, evaluate


@dataclass
class OfflineEvalConfig(EvalConfig):
    planner_checkpoint: Path | None = None
    """The planner's checkpoint: hp-planner's --checkpoint-dir (run_dir/planner), hp-run's run directory or a
    <task>/planner.pt. Success is then reported with its subgoals and without them, on the same starts and goals."""
    reverse_decoding: bool | None = None
    """Only for planner checkpoints from before they recorded it: set if the planner ran with --reverse-decoding."""


def main(argv: list[str] | None = None) -> None:
    from hindsight_planner import CheckpointError, load_planner

    argv = sys.argv[1:] if argv is None else argv
    config = tyro.cli(
        OfflineEvalConfig,
        args=argv,
        prog="hp-eval",
        config=CLI_STYLE,
        description="Evaluate a worker checkpoint without any service: with a planner checkpoint's "
        "subgoals and without them, on the same starts and goals; --video records episodes.",
    )
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    planner = None
    try:
        if config.planner_checkpoint is not None:
            from agent_worker.checkpoint import load_meta

            task = load_meta(config.checkpoint)["env"]
            planner = load_planner(config.planner_checkpoint, task, config.reverse_decoding)
    except (CheckpointError, FileNotFoundError) as exc:
        print(f"hp-eval: {exc}", file=sys.stderr)
        sys.exit(2)
    result = evaluate(config, planner)
    if planner is not None:
        result["planner_checkpoint"] = str(planner.source)
        result["planner_train_steps"] = planner.train_steps
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
