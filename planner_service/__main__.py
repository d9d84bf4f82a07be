"""hp-planner: run the planner service (by default also the Zenoh router)."""

from __future__ import annotations

import logging
import signal
import sys
import threading

import tyro

from hp_common.accel import UnsupportedCompute, resolve_compute
from planner_service.config import PlannerServiceConfig
from planner_service.planner import parse_task_settings
from planner_service.service import PLANNER_KEEPS_FP32, run


def main_config(config: PlannerServiceConfig) -> None:
    logging.basicConfig(level=getattr(logging, config.log_level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()

    def _stop(signum, frame):
        logging.getLogger("hp.planner").info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    run(config, stop)


def parse_args(argv: list[str] | None = None) -> PlannerServiceConfig:
    config = tyro.cli(PlannerServiceConfig, args=argv, prog="hp-planner", config=(tyro.conf.EnumChoicesFromValues,),
                      description="The Hindsight Planner service: trains from episode messages, answers subgoal "
                                  "queries over Zenoh (by default it is also the Zenoh router).")
    try:
        parse_task_settings(config.task_settings)
        resolve_compute(config.device, config.precision, auto_bf16=PLANNER_KEEPS_FP32)  # refused here, with one line, before anything starts
    except (ValueError, UnsupportedCompute) as exc:
        print(f"hp-planner: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    return config


def main() -> None:
    main_config(parse_args())


if __name__ == "__main__":
    main()
