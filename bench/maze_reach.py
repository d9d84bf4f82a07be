"""How far can a maze policy walk? Its success on goals a set distance straight down the start's corridor.

A maze's test goals lie a cell or more from the start (4 m for the ant), so a test success of 0 does not say
whether the policy has learnt nothing or has learnt to reach the goals near it and not yet the far ones: the
second is where HER's relabelled goals, taken from the agent's own short moves, leave it, and what HP's
subgoals are for. This plays a checkpoint's deterministic policy (the worker's test policy, no planner) from
the maze's start on goals placed `d` metres down the straight corridor that leaves the start cell (east on the
U, west on the G), where no wall stands between the two, and reports per distance the env's success at the
last step, the closest approach and the final distance to the goal.

    python bench/maze_reach.py results/experiments-gamma0.98-ant-gear60/AntMazeU-v5/her/seed0/worker-0/checkpoint \\
        --distances 1 2 4 8 --episodes 10
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import tyro

from agent_worker import checkpoint
from agent_worker.__main__ import EvalConfig, eval_worker_config
from agent_worker.loop import Worker
from agent_worker.mazes import MAZES, RESET


@dataclass
class Args:
    checkpoint: tyro.conf.Positional[Path]
    """A maze worker's checkpoint directory (run_dir/worker-N/checkpoint)."""
    distances: list[float] = field(default_factory=lambda: [1.0, 2.0, 4.0, 8.0])
    """Goal distances from the start, in metres, straight down the start's corridor."""
    episodes: int = 10
    """Episodes per distance."""
    seed: int = 1234
    """Seed of the env (the start's noise)."""
    out: Path | None = None
    """Also write the result here as JSON."""


def start_corridor(maze_map: list[list]) -> tuple[np.ndarray, int]:
    """The world direction (x east, y north: gymnasium-robotics' maze rows run north to south) of the longest
    straight run of free cells leaving the reset cell, and its length in cells beyond the reset cell."""
    grid = np.array([[cell != 1 for cell in row] for row in maze_map])
    ((row, col),) = [(r, c) for r, line in enumerate(maze_map) for c, cell in enumerate(line) if cell == RESET]
    best, best_run = None, 0
    for d_row, d_col in ((0, 1), (0, -1), (-1, 0), (1, 0)):
        run = 0
        while grid[row + (run + 1) * d_row, col + (run + 1) * d_col]:  # the map's walls bound every run
            run += 1
        if run > best_run:
            best, best_run = np.array([d_col, -d_row], float), run
    if best is None:
        raise ValueError("the reset cell has no free neighbour")
    return best, best_run


def reach_stats(distances_to_goal: np.ndarray, successes: np.ndarray) -> dict[str, float]:
    """distances_to_goal (episodes, steps + 1) from the reset on; successes (episodes,) at the last step."""
    closest = distances_to_goal.min(axis=1)
    return {
        "episodes": int(len(successes)),
        "success": float(np.mean(successes)),
        "closest_m_median": float(np.median(closest)),
        "final_m_median": float(np.median(distances_to_goal[:, -1])),
        "start_m": float(np.median(distances_to_goal[:, 0])),
    }


def play(worker: Worker, distance: float, direction: np.ndarray, episodes: int) -> dict[str, float]:
    env = worker.test_envs[0]
    rng = np.random.default_rng(0)  # unused by the deterministic policy
    distances, successes = [], []
    for _ in range(episodes):
        obs, _ = env.reset()
        maze = env.unwrapped
        maze.goal = obs["achieved_goal"] + distance * direction  # step() judges and reports self.goal
        maze.update_target_site_pos()
        obs = {**obs, "desired_goal": maze.goal.copy()}
        trace, success = [np.linalg.norm(obs["achieved_goal"] - maze.goal)], False
        done = False
        while not done:
            u = worker.agent.act(obs["observation"][None], obs["desired_goal"][None], rng)[0]
            obs, _, terminated, truncated, info = env.step(u)
            trace.append(np.linalg.norm(obs["achieved_goal"] - maze.goal))
            success, done = bool(info["success"]), terminated or truncated
        distances.append(np.pad(trace, (0, env.spec.max_episode_steps + 1 - len(trace)), mode="edge"))
        successes.append(success)
    return reach_stats(np.array(distances), np.array(successes))


def main(args: Args) -> dict:
    torch.set_num_threads(1)
    meta = checkpoint.load_meta(args.checkpoint)
    if meta["env"] not in MAZES:
        raise SystemExit(f"{meta['env']} is not one of our mazes ({', '.join(MAZES)})")
    worker = Worker(eval_worker_config(meta, EvalConfig(checkpoint=args.checkpoint, episodes=1, seed=args.seed)))
    worker.agent.load_state(checkpoint.load_policy(args.checkpoint))
    direction, cells = start_corridor(MAZES[meta["env"]][1])
    cell_m = worker.test_envs[0].unwrapped.maze.maze_size_scaling
    if max(args.distances) > cells * cell_m:
        raise SystemExit(
            f"--distances: the start's corridor is {cells} cells of {cell_m:g} m; goals past "
            f"{cells * cell_m:g} m would lie in a wall or round a corner"
        )
    rows = []
    for d in args.distances:
        rows.append({"distance_m": d, **play(worker, d, direction, args.episodes)})
        print(json.dumps(rows[-1]), file=sys.stderr)
    result = {
        "checkpoint": str(args.checkpoint),
        "env": meta["env"],
        "trained_episodes": meta["episodes"],
        "ant_gear": meta["config"].get("ant_gear"),
        "rows": rows,
    }
    print("| distance (m) | success | closest approach, median (m) | final distance, median (m) |")
    print("| --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['distance_m']:g} | {r['success']:.2f} | {r['closest_m_median']:.2f} | {r['final_m_median']:.2f} |")
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
