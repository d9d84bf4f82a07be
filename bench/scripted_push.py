"""Can a 50-step episode reach a push task's goals at all? A hand-written pusher answers.

No learning: the pusher lifts the gripper clear of the block, moves it behind the block on
the line from the block to the goal, lowers it, and pushes along that line (correcting
sideways drift), slowing down as the block nears the goal. If it reaches the goals of a task
within the time limit, that task is feasible as set up, and an agent that fails it fails at
exploring or learning, not at the impossible.

    python bench/scripted_push.py --env-id RestrictedFetchPush-v4 RestrictedFetchPushStraight-v4 FetchPush-v4
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import tyro

from agent_worker.envs import make_env

BEHIND_M = 0.055  # gripper centre behind the block's centre: half the block (2.5 cm) + fingers + gap
CLEARANCE_M = 0.08  # height above the block's centre while moving round it (the block is 5 cm tall)
GAIN = 10.0  # action per metre of position error (an action of 1 moves the gripper ~5 cm)


class ScriptedPusher:
    """Phases: lift, go behind the block, lower, push. One instance per episode."""

    def __init__(self) -> None:
        self.phase = "lift"

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        grip, block, goal = obs["observation"][:3], obs["achieved_goal"], obs["desired_goal"]
        to_goal = (goal - block)[:2]
        distance = float(np.linalg.norm(to_goal))
        direction = to_goal / (distance + 1e-9)
        behind = block[:2] - direction * BEHIND_M
        if self.phase == "lift":
            target = np.r_[grip[:2], block[2] + CLEARANCE_M]
            if grip[2] > block[2] + CLEARANCE_M - 0.015:
                self.phase = "go_behind"
        if self.phase == "go_behind":
            target = np.r_[behind, block[2] + CLEARANCE_M]
            if np.linalg.norm(grip[:2] - behind) < 0.01:
                self.phase = "lower"
        if self.phase == "lower":
            target = np.r_[behind, block[2]]
            if abs(grip[2] - block[2]) < 0.01:
                self.phase = "push"
        if self.phase == "push":
            offset = behind - grip[:2]
            sideways = offset - np.dot(offset, direction) * direction
            target = np.r_[grip[:2] + direction * min(0.05, max(distance - 0.005, 0.0)) + sideways, block[2]]
        return np.r_[np.clip((target - grip) * GAIN, -1.0, 1.0), -1.0]  # gripper closed


def run_episode(env, seed: int) -> tuple[bool, float]:
    """(success at the last step, final block-to-goal distance in metres)."""
    obs, _ = env.reset(seed=seed)
    pusher = ScriptedPusher()
    info = {}
    for _ in range(env.spec.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(pusher.act(obs))
        if terminated or truncated:
            break
    return bool(info.get("is_success", 0.0)), float(np.linalg.norm(obs["achieved_goal"] - obs["desired_goal"]))


@dataclass
class Args:
    env_id: list[str] = field(default_factory=lambda: ["RestrictedFetchPush-v4", "RestrictedFetchPushStraight-v4"])
    """Push tasks to try (any Fetch push id)."""
    episodes: int = 50
    """Episodes per task (seeds 0..episodes-1)."""


def main(args: Args) -> dict[str, dict[str, float]]:
    report = {}
    for env_id in args.env_id:
        env = make_env(env_id)
        results = [run_episode(env, seed) for seed in range(args.episodes)]
        report[env_id] = {
            "success": float(np.mean([s for s, _ in results])),
            "median_final_distance_m": float(np.median([d for _, d in results])),
        }
        print(
            f"{env_id}: scripted pusher reached {sum(s for s, _ in results)}/{args.episodes} goals in 50 steps; "
            f"median final distance {report[env_id]['median_final_distance_m']:.3f} m"
        )
    return report


if __name__ == "__main__":
    main(tyro.cli(Args))
