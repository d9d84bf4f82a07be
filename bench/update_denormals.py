"""Why a worker's DDPG update slows down within a run (issue 19), settled on one checkpoint.

Loads the training state a run left (networks and Adam moments), counts its float32 denormals
(non-zero values under 1.18e-38, which x86 CPUs compute with a slow microcode path), and times
the same 40 updates on it and on a fresh agent of the same shape, with `torch.set_flush_denormal`
off and on, alternating, several rounds (the machine's noise is larger than a single round).
Prints a markdown table for docs/results.md.

    python bench/update_denormals.py results/group-FetchPush-v4-off/g2-s1/worker-0/checkpoint/training.pt
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from agent_worker.ddpg import DDPGAgent, DDPGHyperParams

TINY = torch.finfo(torch.float32).tiny


@dataclass
class Args:
    checkpoint: tyro.conf.Positional[Path]
    """A worker's checkpoint/training.pt (written by every run)."""
    rounds: int = 4
    """Rounds of (flush off, flush on); each times 40 updates per agent."""
    updates: int = 40
    """Updates per timing (one cycle's worth)."""


def denormals(tensors: list[torch.Tensor]) -> tuple[int, int]:
    n = sum(int(((t.abs() > 0) & (t.abs() < TINY)).sum()) for t in tensors)
    return n, sum(t.numel() for t in tensors)


def time_flush_off_and_on(
    runs: dict[str, Callable[[], Callable[[], None]]],
    units: int,
    rounds: int,
    clock: Callable[[], float] = time.perf_counter,
) -> dict[tuple[str, bool], list[float]]:
    """ms per unit of work of each run, with `torch.set_flush_denormal` off and on, alternating, `rounds` times.
    runs: name -> a function that sets up a fresh state and returns the work to time (`units` units of it)."""
    times: dict[tuple[str, bool], list[float]] = {}
    for _ in range(rounds):
        for flush in (False, True):
            torch.set_flush_denormal(flush)
            for name, setup in runs.items():
                work = setup()
                t = clock()
                work()
                times.setdefault((name, flush), []).append(1000 * (clock() - t) / units)
    torch.set_flush_denormal(False)
    return times


def print_times(times: dict[tuple[str, bool], list[float]], what: str, digits: int) -> None:
    print(f"\n| state | flush denormals | {what} | all rounds |\n| --- | --- | --- | --- |")
    for (name, flush), ms in times.items():
        print(
            f"| {name} | {'on' if flush else 'off'} | {np.median(ms):.{digits}f} | {', '.join(f'{m:.{digits}f}' for m in ms)} |"
        )


def agent_tensors(agent: DDPGAgent) -> dict[str, list[torch.Tensor]]:
    moments = [
        s[k]
        for opt in (agent.actor_opt, agent.critic_opt)
        for s in opt.state.values()
        for k in ("exp_avg", "exp_avg_sq")
    ]
    weights = [
        p.detach()
        for net in (agent.actor, agent.critic, agent.actor_target, agent.critic_target)
        for p in net.parameters()
    ]
    return {"weights": weights, "Adam moments": moments}


def main(args: Args) -> None:
    torch.set_num_threads(1)
    state = torch.load(args.checkpoint, weights_only=True)
    in_dim = state["actor"]["net.0.weight"].shape[1]
    goal_dim = state["goal_norm"]["sum"].shape[0]
    action_dim = state["actor"][f"net.{2 * DDPGHyperParams().layers}.weight"].shape[0]
    obs_dim = in_dim - goal_dim
    late = DDPGAgent(obs_dim, goal_dim, action_dim, 1.0, DDPGHyperParams(gamma=0.98))
    late.load_state(state)
    fresh = DDPGAgent(obs_dim, goal_dim, action_dim, 1.0, DDPGHyperParams(gamma=0.98))

    rng = np.random.default_rng(0)
    batches = [
        {
            "obs": rng.standard_normal((256, obs_dim)).astype(np.float32),
            "next_obs": rng.standard_normal((256, obs_dim)).astype(np.float32),
            "goals": rng.standard_normal((256, goal_dim)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (256, action_dim)).astype(np.float32),
            "rewards": -rng.integers(0, 2, 256).astype(np.float32),
        }
        for _ in range(args.updates)
    ]

    print(f"checkpoint: {args.checkpoint}\n")
    print("| tensors | denormal values | of |\n| --- | --- | --- |")
    for name, tensors in agent_tensors(late).items():
        n, total = denormals(tensors)
        print(f"| {name} | {n:,} ({n / total:.0%}) | {total:,} |")

    def updates_of(agent: DDPGAgent) -> Callable[[], None]:
        a = copy.deepcopy(agent)  # every timing starts from the same state
        return lambda: [a.update(b) for b in batches]

    times = time_flush_off_and_on(
        {"fresh agent": lambda: updates_of(fresh), "the checkpoint's state": lambda: updates_of(late)},
        args.updates,
        args.rounds,
    )
    print_times(times, "ms per update (median of rounds)", digits=1)


if __name__ == "__main__":
    main(tyro.cli(Args))
