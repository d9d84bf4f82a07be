"""How often does the ant of an ant maze end up on its back? From a run's replay, and from exploration alone.

gymnasium-robotics' AntMaze never ends an episode early (the paper's semantics: one 700-step attempt
at one goal), so an ant that flips stays flipped for the rest of the episode, and an upside-down ant
crawls, but slowly. This reads each episode's torso orientation from the stored observations
(AntMaze's observation starts with the torso's height and its unit quaternion w, x, y, z) and reports,
per window of episodes, the share that ended upside down and the median step of the first flip. With
--exploration it also plays episodes with exploration alone (the worker's rule with a zero action in
place of the policy's: a uniformly random action with probability random_eps, else Gaussian noise of
std noise_eps around zero), which says how much of the flipping the exploration does by itself.

    python bench/ant_flips.py results/experiments/AntMazeU-v5/*/seed0/worker-0 --window 400
    python bench/ant_flips.py --exploration 1.0 0.2 0.3 0.2 0.1 0.2 0.0 0.2 --episodes 10
    python bench/ant_flips.py --exploration 1.0 0.2 0.3 0.2 --episodes 10 --ant-gear 60
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro
from planner_start import kept_episodes_in_order

from agent_worker.checkpoint import load_replay
from agent_worker.mazes import ANT_TORSO_QUATERNION as QUATERNION
from agent_worker.mazes import GYMNASIUM_ANT_GEAR, upside_down


@dataclass
class Args:
    runs: tyro.conf.Positional[list[Path]] = field(default_factory=list)
    """Worker run directories of an ant maze (each with checkpoint/replay.npz)."""
    window: int = 400
    """Episodes per row."""
    exploration: list[tuple[float, float]] = field(default_factory=list)
    """(random_eps, noise_eps) pairs to play with exploration alone, one after another: 0.3 0.2 0.0 0.2."""
    episodes: int = 10
    """Episodes per --exploration pair."""
    env: str = "AntMazeU-v5"
    """The maze for --exploration."""
    ant_gear: float | None = None
    """The ant's motor gear for --exploration (None: gymnasium's 150; the worker's --ant-gear)."""
    seed: int = 0


def flip_stats(flipped: np.ndarray, lengths: np.ndarray) -> dict[str, float]:
    """flipped (n, T+1) per step (padding past each length ignored), lengths (n,)."""
    steps = np.arange(flipped.shape[1])[None, :] <= lengths[:, None]
    flipped = flipped & steps
    ever = flipped.any(axis=1)
    return {
        "episodes": int(len(lengths)),
        "ended_upside_down": float(flipped[np.arange(len(lengths)), lengths].mean()),
        "ever_flipped": float(ever.mean()),
        "median_first_flip_step": float(np.median(flipped.argmax(axis=1)[ever])) if ever.any() else float("nan"),
        "steps_upside_down": float(flipped.sum() / steps.sum()),
    }


def from_replay(run: Path, window: int) -> list[dict]:
    replay = load_replay(run / "checkpoint")
    if replay is None:
        raise SystemExit(f"{run}: no checkpoint/replay.npz")
    gone, kept = kept_episodes_in_order(replay)
    flipped, lengths = upside_down(replay["obs"][kept][..., QUATERNION]), replay["lengths"][kept]
    return [
        {
            "first_episode": gone + first + 1,
            **flip_stats(flipped[first : first + window], lengths[first : first + window]),
        }
        for first in range(0, len(kept), window)
    ]


def from_exploration(
    env_id: str, random_eps: float, noise_eps: float, episodes: int, seed: int, ant_gear: float | None = None
) -> dict[str, float]:
    from agent_worker.envs import make_env

    env = make_env(env_id, seed=seed, ant_gear=ant_gear)
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    rows = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        quaternions = [obs["observation"][QUATERNION]]
        done = False
        while not done:
            if rng.random() < random_eps:
                action = rng.uniform(low, high)
            else:
                action = np.clip(rng.normal(0.0, noise_eps * high), low, high)
            obs, _, terminated, truncated, _ = env.step(action)
            quaternions.append(obs["observation"][QUATERNION])
            done = terminated or truncated
        rows.append(upside_down(np.array(quaternions)))
    T = max(len(r) for r in rows)
    flipped = np.array([np.pad(r, (0, T - len(r))) for r in rows])
    return flip_stats(flipped, np.array([len(r) - 1 for r in rows]))


def main(args: Args) -> dict:
    report: dict = {}
    for run in args.runs:
        rows = report[str(run)] = from_replay(run, args.window)
        print(
            f"\n{run}\n\n| episodes | ended upside down | flipped at some step | median step of the first flip | "
            "steps upside down |\n| --- | --- | --- | --- | --- |"
        )
        for r in rows:
            print(
                f"| {r['first_episode']:,}-{r['first_episode'] + r['episodes'] - 1:,} | {r['ended_upside_down']:.0%} | "
                f"{r['ever_flipped']:.0%} | {r['median_first_flip_step']:.0f} | {r['steps_upside_down']:.0%} |"
            )
    if args.exploration:
        gear = args.ant_gear or GYMNASIUM_ANT_GEAR
        print(
            f"\nExploration alone on {args.env}, gear {gear:g}, {args.episodes} episodes each:\n\n"
            "| random_eps | noise_eps | ended upside down | median step of the first flip |\n| --- | --- | --- | --- |"
        )
    for random_eps, noise_eps in args.exploration:
        r = report[f"exploration {random_eps} {noise_eps}"] = from_exploration(
            args.env, random_eps, noise_eps, args.episodes, args.seed, args.ant_gear
        )
        print(f"| {random_eps} | {noise_eps} | {r['ended_upside_down']:.0%} | {r['median_first_flip_step']:.0f} |")
    return report


if __name__ == "__main__":
    main(tyro.cli(Args))
