"""One episode played with a policy and (optionally) a plan, recorded as an MP4 with its goals drawn.

`play_episode` is Algorithm 1 for one env: the plan [g_1 .. g_k] is asked for once at the reset, the
policy pursues g_j until it is reached (agent_worker.subgoals), then g_{j+1}, and finally g. With
`render=True` every frame is an offscreen MuJoCo image (MUJOCO_GL=egl) with markers: the desired goal
g in red, each subgoal in its order colour (brown, yellow, green, blue, ...), the goal being pursued
drawn large and opaque, the others small and faint. Fetch: spheres at the goal positions. Mazes: the
maze from above, spheres at the (x, y) goals. Hand: boxes in each planned pose beside the env's own
target block (which shows g); on tasks that ignore position they stand in a column above it.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen on a machine without a display; set before mujoco loads

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np

from agent_worker.envs import episode_success
from agent_worker.subgoals import advance_subgoal, goal_sequence
from hp_common.goal_geometry import GoalGeometry

ORDER_COLORS = ["#8c510a", "#dfc27d", "#35978f", "#2166ac", "#762a83", "#1b7837"]
GOAL_COLOR = "#d7191c"
Act = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (observation, goal pursued) -> action
Plan = Callable[[np.ndarray, np.ndarray], "np.ndarray | None"]  # (start achieved goal, final goal) -> (k, d) or None


@dataclass
class PlayedEpisode:
    success: float  # the env's verdict at the last step (envs.episode_success)
    desired_goal: np.ndarray  # g
    subgoals: np.ndarray  # (k, d) the plan followed; (0, d) without one
    reached: int  # subgoals passed (0 .. k)
    steps: int
    frames: list[np.ndarray] = field(default_factory=list)  # (H, W, 3) uint8, one per step and one at the reset


def play_episode(
    env: gym.Env,
    act: Act,
    plan: Plan | None,
    geometry: GoalGeometry,
    factor: float = 2.0,
    seed: int | None = None,
    render: bool = False,
) -> PlayedEpisode:
    """One deterministic episode as the workers' rollouts play it (subgoal switch before each action)."""
    obs, _ = env.reset(seed=seed)
    goal = np.asarray(obs["desired_goal"], np.float32).copy()
    subgoals = plan(np.asarray(obs["achieved_goal"], np.float32).copy(), goal.copy()) if plan is not None else None
    schedule = goal_sequence(subgoals, goal)
    index, success, steps = 0, 0.0, 0
    frames: list[np.ndarray] = []
    while True:
        index = advance_subgoal(index, obs["achieved_goal"], schedule, geometry, factor)
        if render:
            frames.append(render_with_goals(env, goal, schedule[:-1], index))
        action = act(np.asarray(obs["observation"], np.float32), schedule[index])
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        if terminated or truncated:
            success = episode_success(info)
            break
    index = advance_subgoal(index, obs["achieved_goal"], schedule, geometry, factor)
    if render:
        frames.append(render_with_goals(env, goal, schedule[:-1], index))
    return PlayedEpisode(success, goal, schedule[:-1].copy(), index, steps, frames)


def _rgba(color: str, alpha: float) -> np.ndarray:
    from matplotlib.colors import to_rgba

    return np.array(to_rgba(color, alpha), np.float32)


def _maze_viewer(env: gym.Env):
    """The maze's robot renderer, its camera above the maze and its walls faint (set once per env)."""
    import mujoco

    unwrapped = env.unwrapped
    robot = getattr(unwrapped, "point_env", None) or unwrapped.ant_env
    viewer = robot.mujoco_renderer._get_viewer("rgb_array")
    if not getattr(unwrapped, "_hp_video_camera", False):
        maze = unwrapped.maze
        model = robot.model
        for g in range(model.ngeom):
            if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "").startswith("block_"):
                model.geom_rgba[g, 3] = 0.4
        viewer.cam.lookat[:] = (0.0, 0.0, 0.0)
        viewer.cam.distance = 1.6 * maze.maze_size_scaling * max(maze.map_length, maze.map_width)
        viewer.cam.elevation, viewer.cam.azimuth = -90.0, 90.0
        unwrapped._hp_video_camera = True
    return viewer


def render_with_goals(env: gym.Env, desired_goal: np.ndarray, subgoals: np.ndarray, active: int) -> np.ndarray:
    """The env's rgb_array frame with g and the subgoals as markers; `active` indexes [subgoals..., g]."""
    import mujoco

    unwrapped = env.unwrapped
    maze = getattr(unwrapped, "maze", None)
    k = len(subgoals)
    colors = [*(ORDER_COLORS[j % len(ORDER_COLORS)] for j in range(k)), GOAL_COLOR]
    goals = [*subgoals, desired_goal]
    if maze is not None:
        viewer = _maze_viewer(env)
        scale = maze.maze_size_scaling
        for j, (g, color) in enumerate(zip(goals, colors)):
            big = j == active
            viewer.add_marker(
                pos=np.array([g[0], g[1], 0.25 * scale]),
                size=np.full(3, (0.16 if big else 0.08) * scale),
                rgba=_rgba(color, 1.0 if big else 0.45),
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                label="",
            )
    elif len(desired_goal) == 7:  # the Hand: position + quaternion (w, x, y, z)
        viewer = unwrapped.mujoco_renderer._get_viewer("rgb_array")
        ignore_position = getattr(unwrapped, "target_position", None) == "ignore"
        for j, (g, color) in enumerate(zip(goals, colors)):
            if j == k:
                continue  # g is the env's own target block
            position = np.asarray(g[:3], np.float64).copy()
            if ignore_position:  # the env draws g 0.15 m to the side; the plan's poses stand in a row beside it
                position = np.asarray(desired_goal[:3], np.float64) + np.array([0.15, 0.07 * (j + 1), 0.0])
            mat = np.zeros(9)
            quat = np.asarray(g[3:], np.float64)
            mujoco.mju_quat2Mat(mat, quat / max(np.linalg.norm(quat), 1e-8))
            big = j == active
            viewer.add_marker(
                pos=position,
                size=np.full(3, 0.025 if big else 0.018),
                mat=mat,
                rgba=_rgba(color, 1.0 if big else 0.45),
                type=mujoco.mjtGeom.mjGEOM_BOX,
                label="",
            )
    else:  # Fetch and other 3-D position goals
        viewer = unwrapped.mujoco_renderer._get_viewer("rgb_array")
        centre = getattr(unwrapped, "initial_gripper_xpos", None)
        if centre is not None and not getattr(unwrapped, "_hp_video_camera", False):  # the table, closer
            viewer.cam.lookat[:] = np.asarray(centre[:3], np.float64) + np.array([0.1, 0.0, -0.12])
            viewer.cam.distance, viewer.cam.elevation, viewer.cam.azimuth = 1.0, -35.0, 150.0
            unwrapped._hp_video_camera = True
        for j, (g, color) in enumerate(zip(goals, colors)):
            big = j == active
            viewer.add_marker(
                pos=np.asarray(g[:3], np.float64),
                size=np.full(3, 0.03 if big else 0.015),
                rgba=_rgba(color, 0.9 if big else 0.4),
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                label="",
            )
    return np.asarray(env.render(), np.uint8).copy()


def write_video(frames: list[np.ndarray], path: Path, fps: int = 25) -> Path:
    """An H.264 MP4 of the frames (imageio with its ffmpeg plugin, imageio-ffmpeg)."""
    import imageio.v2 as imageio

    if not frames:
        raise ValueError(f"{path}: no frames to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    # macro_block_size=1: the frames' own size, not rounded up to a multiple of 16.
    with imageio.get_writer(
        path, fps=fps, codec="libx264", macro_block_size=1, quality=7, ffmpeg_log_level="error"
    ) as writer:
        for frame in frames:
            writer.append_data(frame)
    return path
