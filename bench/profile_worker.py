"""Where a worker's time goes: one cycle split into env stepping, acting, replay sampling
and DDPG updates, with the reference settings (2 rollouts x 50 steps, 40 updates of batch
256 per cycle). Prints a markdown table for docs/results.md.

    python bench/profile_worker.py --env FetchPush-v4 --cycles 10
    python bench/profile_worker.py --env FetchPush-v4 --cycles 10 --precision fp32 bf16

With several --precision values each is timed in turn in this one process, on workers built alike (same seed).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
import tyro

from agent_worker.config import WorkerConfig
from agent_worker.ddpg import DDPGAgent
from agent_worker.loop import Worker
from hp_common.accel import Device, Precision


@dataclass
class Args:
    env: str = "FetchPush-v4"
    """Env id."""
    cycles: int = 10
    """Cycles to time (after 2 warm-up cycles)."""
    updates: int = 40
    """DDPG updates per cycle."""
    batch_size: int = 256
    """Batch per update."""
    precision: list[Precision] = field(default_factory=lambda: [Precision.AUTO])
    """Learner precisions to time, one after the other."""
    device: Device = Device.AUTO
    """Learner device."""


class Timed:
    """Wall time per part, and this process's CPU time (which other processes on a shared machine move less)."""

    def __init__(self):
        self.total = {}
        self.cpu = {}

    def wrap(self, name, fn):
        def timed(*a, **kw):
            t, c = time.perf_counter(), time.process_time()
            try:
                return fn(*a, **kw)
            finally:
                self.total[name] = self.total.get(name, 0.0) + time.perf_counter() - t
                self.cpu[name] = self.cpu.get(name, 0.0) + time.process_time() - c

        return timed


def main(args: Args) -> None:
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as hp-worker does
    for precision in args.precision:
        profile(args, precision)


def profile(args: Args, precision: Precision) -> None:
    w = Worker(
        WorkerConfig(
            env=args.env,
            updates=args.updates,
            batch_size=args.batch_size,
            progress=False,
            tensorboard=False,
            precision=precision,
            device=args.device,
        )
    )
    print(f"\n{args.env}, learner: {w.compute.describe()}\n")
    timer = Timed()
    for env in w.envs:
        env.step = timer.wrap("env.step", env.step)
        env.reset = timer.wrap("env.reset", env.reset)
    w.agent.act = timer.wrap("actor (acting)", w.agent.act)
    w.buffer.sample = timer.wrap("replay sample + HER + reward", w.buffer.sample)
    update = timer.wrap("DDPG update", DDPGAgent.update)
    w.agent.update = lambda batch: update(w.agent, batch)

    def cycle():
        batch = w.collect()
        timer.wrap("store + normaliser", w.store)(batch)
        for _ in range(args.updates):
            w.agent.update(w.buffer.sample(args.batch_size))
        timer.wrap("target update", w.agent.update_targets)()
        return batch.env_steps

    for _ in range(2):
        cycle()
    timer.total.clear()
    timer.cpu.clear()
    t0 = time.perf_counter()
    steps = sum(cycle() for _ in range(args.cycles))
    wall = time.perf_counter() - t0
    print("| part | ms per cycle | share |\n| --- | --- | --- |")
    for name, total in sorted(timer.total.items(), key=lambda kv: -kv[1]):
        print(f"| {name} | {1000 * total / args.cycles:.1f} | {total / wall:.0%} |")
    other = wall - sum(timer.total.values())
    print(f"| other (loop, bookkeeping) | {1000 * other / args.cycles:.1f} | {other / wall:.0%} |")
    print(
        f"\n{steps / wall:.0f} env steps/s with {args.updates} updates of batch {args.batch_size} per "
        f"{steps // args.cycles} env steps; one update = {1000 * timer.total['DDPG update'] / (args.cycles * args.updates):.2f} ms "
        f"({1000 * timer.cpu['DDPG update'] / (args.cycles * args.updates):.2f} ms of CPU time)"
    )


if __name__ == "__main__":
    main(tyro.cli(Args, config=(tyro.conf.EnumChoicesFromValues,)))
