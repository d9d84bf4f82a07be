"""The paper's ant mazes (Sec. 5.1, Fig. 3a-b), and their point-mass twins, registered under our ids.

An episode is one attempt at one goal, as in the paper: the agent starts in one fixed cell of the
maze (the end of the U, the tip of the G), a goal is drawn in one of the other free cells at every
reset, and the episode runs its whole time limit (`continuing_task=True`, `reset_target=False`: it
never terminates early, and a goal once reached stays where it is, so success is judged at the last
step exactly as in Fetch). gymnasium-robotics adds uniform noise of +-0.25 cell to both the start and
the goal, so "fixed" means fixed to within a quarter of a cell.

- `AntMazeU-v5`, `AntMazeG-v5`: gymnasium-robotics' AntMaze v5 (8-DoF ant, cells of 4 m, success
  within 0.45 m, reward 0/1). The observation leaves out the contact forces (27 numbers, not 105):
  the gym ant the paper built on reported them as zeros under MuJoCo 2, and they are large and noisy.
  The worker appends the ant's x, y to it (29), which gymnasium-robotics reports only as the achieved
  goal (AntPositionInObservation).
- `PointMazeU-v3`, `PointMazeG-v3`: the same maps with a point mass (cells of 1 m), whose steps are
  an order of magnitude cheaper: the cheap replicate, and the CI run of the 0/1 path.

The U map is gymnasium-robotics' own U-maze. The G map is ours: the paper shows its G-maze only as a
picture, so this is the letter G drawn on a grid (top bar, left side, bottom bar, right side up to
the middle, a short bar inwards), 13 cells of corridor from the start to the far end against the
U's 6. Its time limits grow with the corridor: 650 steps for the point (300 on the U), 1,500 for the
ant (700 on the U).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

RESET = "r"  # the start cell (gymnasium-robotics' map legend: 1 wall, 0 free, "r" reset cell)

# Rows top to bottom. The start is the top-left end of the U; goals lie anywhere else in it.
U_MAP = [
    [1, 1, 1, 1, 1],
    [1, RESET, 0, 0, 1],
    [1, 1, 1, 0, 1],
    [1, 0, 0, 0, 1],
    [1, 1, 1, 1, 1],
]

# The start is the tip of the G's top bar; the corridor runs left, down, right, up, then in to (3, 3).
G_MAP = [
    [1, 1, 1, 1, 1, 1],
    [1, 0, 0, 0, RESET, 1],
    [1, 0, 1, 1, 1, 1],
    [1, 0, 1, 0, 0, 1],
    [1, 0, 1, 1, 0, 1],
    [1, 0, 0, 0, 0, 1],
    [1, 1, 1, 1, 1, 1],
]

_EPISODE = {"reward_type": "sparse", "continuing_task": True, "reset_target": False}
_ANT = "gymnasium_robotics.envs.maze.ant_maze_v5:AntMazeEnv"
_POINT = "gymnasium_robotics.envs.maze.point_maze:PointMazeEnv"

MAZES = {
    # id: (entry point, map, time limit, extra kwargs)
    "AntMazeU-v5": (_ANT, U_MAP, 700, {"include_cfrc_ext_in_observation": False}),
    "AntMazeG-v5": (_ANT, G_MAP, 1500, {"include_cfrc_ext_in_observation": False}),
    "PointMazeU-v3": (_POINT, U_MAP, 300, {}),
    "PointMazeG-v3": (_POINT, G_MAP, 650, {}),
}


def register_mazes() -> None:
    for env_id, (entry_point, maze_map, steps, extra) in MAZES.items():
        if env_id not in gym.registry:
            gym.register(
                env_id,
                entry_point=entry_point,
                max_episode_steps=steps,
                kwargs={"maze_map": maze_map, **_EPISODE, **extra},
            )


# AntMaze's observation: [torso height, torso orientation as a unit quaternion (w, x, y, z), joint angles, velocities].
ANT_TORSO_QUATERNION = slice(1, 5)


def upside_down(quaternions: np.ndarray) -> np.ndarray:
    """Whether a body is upside down: the world z component of its own z axis is negative. quaternions (..., 4),
    unit, w first; q and -q give the same answer."""
    x, y = quaternions[..., 1], quaternions[..., 2]
    return 1.0 - 2.0 * (x * x + y * y) < 0.0


GYMNASIUM_ANT_GEAR = 150.0  # gymnasium's ant.xml: every motor gives 150 x its action (in [-1, 1])


def set_ant_gear(env: gym.Env, gear: float) -> None:
    """Sets the torque per unit of action of an ant maze's 8 motors (gymnasium's ant: 150); the action space
    stays [-1, 1]. Why: a gentler ant flips less (bench/ant_flips.py; docs/results.md, Mazes, and the
    AntMaze preset, presets/ant_maze.toml)."""
    model = env.unwrapped.ant_env.model
    model.actuator_gear[:, 0] = gear


class AntPositionInObservation(gym.ObservationWrapper):
    """Appends the ant's x, y (the achieved goal) to an ant maze's observation.

    gymnasium-robotics' AntMaze leaves the torso's x, y out of `observation` and reports them only as
    `achieved_goal`, and the policy and critic see (observation, desired goal): without this the agent
    cannot tell where it is, only where the goal is, so no goal can be learnt but by chance (docs/results.md,
    Mazes). PointMaze and Fetch keep the position in their observations already. Appended, not prepended,
    so the torso's height and quaternion keep their indices (ANT_TORSO_QUATERNION)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        space = env.observation_space
        inner, position = space["observation"], space["achieved_goal"]
        self.observation_space = gym.spaces.Dict(
            {
                **space.spaces,
                "observation": gym.spaces.Box(
                    np.concatenate([inner.low, position.low]),
                    np.concatenate([inner.high, position.high]),
                    dtype=inner.dtype,
                ),
            }
        )

    def observation(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {**obs, "observation": np.concatenate([obs["observation"], obs["achieved_goal"]])}


class EndOnFlip(gym.Wrapper):
    """Ends an ant maze's episode, as a terminal state, once the ant lies on its back.

    AntMaze never ends an episode early, and an ant that flips stays flipped: the rest of the attempt is spent
    crawling on its back, where the goals HER takes from its own trajectory are met for free. Ending the episode
    there, with no reward after it and no bootstrapped value (the worker stores the terminal flag), makes flipping
    cost the whole future return instead; what that did is in docs/results.md, Mazes."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if upside_down(np.asarray(obs["observation"][ANT_TORSO_QUATERNION])):
            terminated = True
            info = {**info, "flipped": True}
        return obs, reward, terminated, truncated, info
