"""The planner's subgoals over training (paper Fig. 4), drawn in goal space.

Loads planner snapshots (`hp-planner --keep-snapshots` writes <checkpoint-dir>/<task>/snapshots/
step-<N>.pt), asks each for subgoals for one fixed set of (start, goal) pairs taken from the
env's own resets, and draws one panel per snapshot: start (black), final goal (red star),
subgoals in order (brown, yellow, green, blue, ...), joined by a line; x-y plane of the goal
space (for Fetch: the table seen from above; for a maze: the maze from above, walls in grey; for a
Hand task: the rotation left to the final goal at each step of the plan, and in MuJoCo the target
block in each planned pose, as in the paper's Fig. 4 middle row).

    python bench/visualize_subgoals.py --checkpoint-dir runs/<run>/planner --task FetchPush-v4 --panels 4
"""

from __future__ import annotations

import json
import os

# Offscreen rendering on a machine without a display: EGL works here, OSMesa does not. Set
# before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from agent_worker.envs import is_hand_task, make_env
from hp_common.goal_geometry import rotation_angle
from planner_service import checkpoint as ckpt
from planner_service.planner import PlannerSettings, TaskPlanner

ORDER_COLORS = ["#8c510a", "#dfc27d", "#35978f", "#2166ac", "#762a83", "#1b7837"]


@dataclass
class Args:
    checkpoint_dir: Path
    """The planner's --checkpoint-dir."""
    task: str = "FetchPush-v4"
    """Task (env id) whose snapshots to draw; also samples the start/goal pairs."""
    panels: int = 4
    """Snapshots to draw, spread evenly from the first to the last."""
    pairs: int = 6
    """Start/goal pairs per panel."""
    seed: int = 0
    """Seed of the env resets that give the pairs."""
    reverse_decoding: bool = False
    """Set if the planner was run with --reverse-decoding."""
    out: Path | None = None
    """PNG to write (default <checkpoint-dir>/<task>-subgoals.png)."""
    worker_metrics: Path | None = None
    """A worker's metrics.jsonl from the same run: titles then also say after how many episodes (of its
    training group, if it is in one) the worker first got plans from that snapshot's model (or a newer one)."""
    wall_check_pairs: int = 200
    """For a maze: episode starts over which each snapshot's subgoals are checked against the walls (printed:
    how many lie inside one); 0 to skip."""
    render: bool = True
    """Also render one episode start per snapshot in MuJoCo with the subgoals as spheres
    (<task>-subgoals-render.png; needs offscreen rendering: MUJOCO_GL=egl)."""


def load_planner(path: Path, reverse: bool) -> TaskPlanner:
    state = ckpt.load(path)["planner"]
    hidden = int(state["model"]["encoder.weight_hh"].shape[1])  # LSTMCell: (4 * hidden, hidden)
    planner = TaskPlanner(
        PlannerSettings(
            goal_dim=int(state["settings_goal_dim"]),
            k=int(state["settings_k"]),
            hidden_size=hidden,
            buffer_episodes=len(state["labels"]),
            warmup_episodes=0,
            min_train_steps=0,
            reverse_decoding=reverse,
            # the plans' quaternions are written unit, w >= 0, as the service's
            rotation_threshold=state.get("settings_rotation_threshold"),
        )
    )
    planner.load_state_dict(state)
    return planner


def episodes_at_train_step(metrics: list[dict], train_step: int) -> int | None:
    """Episodes played by the end of the first epoch whose plans came from a model at least `train_step`
    train steps old (`planner_version` is the model's train step count): a training group's episodes over
    all its members (`group_episodes`) where the worker is in one, else the worker's own."""
    for row in metrics:
        if row.get("planner_version", -1) >= train_step:
            return int(row.get("group_episodes", row["episodes"]))
    return None


def panel_title(train_steps: int, metrics: list[dict] | None) -> str:
    title = f"train step {train_steps:,}"
    if metrics is not None:
        episodes = episodes_at_train_step(metrics, train_steps)
        title += f"\n(in use by episode {episodes:,})" if episodes is not None else "\n(after the last epoch)"
    return title


def sample_pairs(task: str, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    env = make_env(task, seed=seed)
    starts, goals = [], []
    for _ in range(n):
        obs, _ = env.reset()
        starts.append(obs["achieved_goal"])
        goals.append(obs["desired_goal"])
    return np.array(starts, np.float32), np.array(goals, np.float32)


def draw_rotation_plans(ax, planner: TaskPlanner, starts: np.ndarray, goals: np.ndarray) -> None:
    """A Hand plan in numbers: the rotation angle (q and -q one orientation) left to the final goal at the
    start, at each subgoal and at the goal (0). A planner that splits the turn falls step by step; one that
    has not learnt yet jumps about. The numbers drawn are also printed, one plan a line."""
    for s, g in zip(starts, goals):
        subgoals, _ = planner.plan(s, g)
        poses = np.concatenate([s[None], subgoals, g[None]])
        left = rotation_angle(poses[:, 3:], np.broadcast_to(g[3:], poses[:, 3:].shape))
        print(f"train step {planner.train_steps}: rad left to the goal " + " ".join(f"{a:.2f}" for a in left))
        ax.plot(range(len(poses)), left, "-", color="0.6", lw=0.8, zorder=1)
        ax.scatter(0, left[0], c="k", s=14, zorder=3)
        for j in range(len(subgoals)):
            ax.scatter(j + 1, left[j + 1], color=ORDER_COLORS[j % len(ORDER_COLORS)], s=22, zorder=2)
        ax.scatter(len(poses) - 1, 0.0, c="r", marker="*", s=60, zorder=3)
    ax.set_xticks(range(planner.s.k + 2), ["start", *[f"sg {j + 1}" for j in range(planner.s.k)], "goal"], fontsize=7)
    ax.set_ylabel("angle to the final goal (rad)", fontsize=8)
    ax.set_ylim(bottom=0.0)


def draw_maze_walls(ax, task: str) -> None:
    """The walls of a maze task (its `maze_map`, 1 = wall) as grey squares in goal coordinates; nothing for
    an env without a maze."""
    from matplotlib.patches import Rectangle

    env = make_env(task)
    maze = getattr(env.unwrapped, "maze", None)
    if maze is not None:
        size = maze.maze_size_scaling
        for r, row in enumerate(maze.maze_map):
            for c, cell in enumerate(row):
                if cell == 1:
                    x, y = maze.cell_rowcol_to_xy((r, c))
                    ax.add_patch(Rectangle((x - size / 2, y - size / 2), size, size, color="0.75", zorder=0))
    env.close()


def in_wall(points: np.ndarray, maze) -> np.ndarray:
    """Whether each (x, y) lies in a wall cell of a gymnasium-robotics maze or outside its map: the cell as the
    maze's own cell_xy_to_rowcol finds it, batched."""
    points = np.asarray(points, np.float64)
    rows = np.floor((maze.y_map_center - points[..., 1]) / maze.maze_size_scaling).astype(int)
    cols = np.floor((points[..., 0] + maze.x_map_center) / maze.maze_size_scaling).astype(int)
    grid = np.array([[cell == 1 for cell in row] for row in maze.maze_map])
    inside = (rows >= 0) & (rows < grid.shape[0]) & (cols >= 0) & (cols < grid.shape[1])
    return ~inside | grid[np.clip(rows, 0, grid.shape[0] - 1), np.clip(cols, 0, grid.shape[1] - 1)]


def wall_share_line(planner: TaskPlanner, task: str, pairs: int, seed: int) -> str | None:
    """For a maze: how many of the planner's subgoals, over `pairs` episode starts, lie inside a wall (a planner
    that has learnt the corridors puts none there); None for an env without a maze."""
    env = make_env(task)
    maze = getattr(env.unwrapped, "maze", None)
    env.close()
    if maze is None:
        return None
    starts, goals = sample_pairs(task, pairs, seed + 1)  # other starts than the panels'
    subgoals = np.stack([planner.plan(s, g)[0] for s, g in zip(starts, goals)])
    walled = in_wall(subgoals[..., :2], maze)
    return (
        f"train step {planner.train_steps}: {int(walled.sum())} of {walled.size} subgoals inside a wall "
        f"({walled.mean():.0%}; {pairs} episode starts)"
    )


def main(args: Args) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    snaps = ckpt.list_snapshots(args.checkpoint_dir, args.task)
    if not snaps:
        raise SystemExit(
            f"no snapshots under {args.checkpoint_dir}/{args.task}/snapshots (run hp-planner --keep-snapshots)"
        )
    picks = [
        snaps[i] for i in sorted(set(np.linspace(0, len(snaps) - 1, min(args.panels, len(snaps))).round().astype(int)))
    ]
    starts, goals = sample_pairs(args.task, args.pairs, args.seed)
    metrics = None
    if args.worker_metrics is not None:
        metrics = [json.loads(line) for line in args.worker_metrics.read_text().splitlines() if line.strip()]
    fig, axes = plt.subplots(1, len(picks), figsize=(max(3.2 * len(picks), 8.0), 3.9), dpi=120, squeeze=False)
    hand = is_hand_task(args.task)
    for ax, path in zip(axes[0], picks):
        draw_maze_walls(ax, args.task)
        planner = load_planner(path, args.reverse_decoding)
        if hand:
            draw_rotation_plans(ax, planner, starts, goals)
            ax.set_title(panel_title(planner.train_steps, metrics), fontsize=9)
            continue
        for s, g in zip(starts, goals):
            subgoals, version = planner.plan(s, g)
            route = np.concatenate([s[None], subgoals, g[None]])
            ax.plot(route[:, 0], route[:, 1], "-", color="0.7", lw=0.8, zorder=1)
            ax.scatter(*s[:2], c="k", s=14, zorder=3)
            ax.scatter(*g[:2], c="r", marker="*", s=60, zorder=3)
            for j, sg in enumerate(subgoals):
                ax.scatter(*sg[:2], color=ORDER_COLORS[j % len(ORDER_COLORS)], s=22, zorder=2)
        ax.set_title(panel_title(planner.train_steps, metrics), fontsize=9)
        if args.wall_check_pairs and (line := wall_share_line(planner, args.task, args.wall_check_pairs, args.seed)):
            print(line)
        ax.set_aspect("equal", adjustable="datalim")
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"{args.task}: "
        + (
            "rotation left to the final goal along each plan"
            if hand
            else "planned subgoals (black start, red goal, colours in order)"
        ),
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.94))  # room for the suptitle above two-line titles
    out = args.out or args.checkpoint_dir / f"{args.task}-subgoals.png"
    fig.savefig(out)
    plt.close(fig)
    print(out)
    if args.render:
        render = render_hand_panels if hand else render_panels
        print(render(args, picks, out.with_name(out.stem + "-render.png"), metrics))
    return out


def render_hand_panels(args: Args, picks: list[Path], out: Path, metrics: list[dict] | None = None) -> Path:
    """A Hand task's subgoals as rendered blocks (paper Fig. 4, middle row): one row per snapshot, one
    image per subgoal and one for the final goal, each the env's target block put in that pose. The
    hand holds the block in its start pose in every image of one episode start; on the tasks that
    ignore position (RotateZ, Parallel, XYZ) every pose is drawn at the final goal's position, which the
    env puts 0.15 m to the side."""
    import matplotlib.pyplot as plt

    env = make_env(args.task, render_mode="rgb_array")
    rows, titles = [], []
    for path in picks:
        planner = load_planner(path, args.reverse_decoding)
        obs, _ = env.reset(seed=args.seed)
        goal = obs["desired_goal"].copy()
        subgoals, _ = planner.plan(obs["achieved_goal"], goal)
        images = []
        for pose in [*subgoals, goal]:
            pose = np.asarray(pose, np.float64).copy()
            if env.unwrapped.target_position == "ignore":  # a position the task never judges: draw it beside the goal's
                pose[:3] = goal[:3]
            env.unwrapped.goal = pose
            images.append(env.render())
        env.unwrapped.goal = goal
        rows.append(images)
        titles.append(panel_title(planner.train_steps, metrics).replace("\n", " "))
    env.close()
    columns = len(rows[0])
    fig, axes = plt.subplots(len(rows), columns, figsize=(2.4 * columns, 2.6 * len(rows)), dpi=120, squeeze=False)
    for r, (images, title) in enumerate(zip(rows, titles)):
        for c, image in enumerate(images):
            ax = axes[r, c]
            ax.imshow(image)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title("final goal" if c == columns - 1 else f"subgoal {c + 1}", fontsize=9)
            if c == 0:
                ax.set_ylabel(title, fontsize=8)
    fig.suptitle(f"{args.task}: the target block in each planned pose (same episode start per row)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(out)
    plt.close(fig)
    return out


def render_panels(args: Args, picks: list[Path], out: Path, metrics: list[dict] | None = None) -> Path:
    """The scene at one episode start, per snapshot, with the planned subgoals as spheres."""
    import matplotlib.pyplot as plt
    import mujoco
    from matplotlib.colors import to_rgba

    env = make_env(args.task, render_mode="rgb_array")
    maze = getattr(env.unwrapped, "maze", None)
    images, titles = [], []
    for path in picks:
        planner = load_planner(path, args.reverse_decoding)
        obs, _ = env.reset(seed=args.seed)
        subgoals, _ = planner.plan(obs["achieved_goal"], obs["desired_goal"])
        if maze is None:
            viewer = env.unwrapped.mujoco_renderer._get_viewer("rgb_array")
            viewer.cam.lookat[:] = obs["achieved_goal"][:3] + (obs["desired_goal"][:3] - obs["achieved_goal"][:3]) / 2
            viewer.cam.distance, viewer.cam.elevation, viewer.cam.azimuth = 0.9, -45.0, 150.0
            positions, size = [np.asarray(sg[:3], np.float64) for sg in subgoals], 0.015
        else:  # the maze from above, its walls at 20 % opacity (paper Fig. 4); subgoals are (x, y)
            robot = getattr(env.unwrapped, "point_env", None) or env.unwrapped.ant_env
            model = robot.model
            for g in range(model.ngeom):
                if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "").startswith("block_"):
                    model.geom_rgba[g, 3] = 0.2
            viewer = robot.mujoco_renderer._get_viewer("rgb_array")
            scale = maze.maze_size_scaling
            viewer.cam.lookat[:] = (0.0, 0.0, 0.0)
            viewer.cam.distance = 1.6 * scale * max(maze.map_length, maze.map_width)
            viewer.cam.elevation, viewer.cam.azimuth = -90.0, 90.0
            positions = [np.array([sg[0], sg[1], 0.25 * scale]) for sg in subgoals]
            size = 0.12 * scale
        for j, position in enumerate(positions):
            viewer.add_marker(
                pos=position,
                size=np.full(3, size),
                label="",
                rgba=np.array(to_rgba(ORDER_COLORS[j % len(ORDER_COLORS)])),
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
            )
        images.append(env.render())
        titles.append(panel_title(planner.train_steps, metrics))
    env.close()
    fig, axes = plt.subplots(1, len(images), figsize=(max(3.2 * len(images), 8.0), 3.9), dpi=120, squeeze=False)
    for ax, image, title in zip(axes[0], images, titles):
        ax.imshow(image)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.suptitle(f"{args.task}: subgoals as spheres (brown, yellow, green, blue in order; red: goal)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.94))  # room for the suptitle above two-line titles
    fig.savefig(out)
    plt.close(fig)
    return out


if __name__ == "__main__":
    main(tyro.cli(Args))
