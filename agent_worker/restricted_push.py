"""Restricted FetchPush (paper Fig. 3(c), Sec. 5.3), registered under two ids.

The object always starts at one fixed spot, and goals are drawn on a line segment several
object widths (the block is 5 cm wide) away from it. HER's relabelled goals then all lie
near the start, far from every desired goal, so uniform task goals no longer do the
exploring for it. Everything else (robot, reward, 50-step limit) is FetchPush-v4.

The paper does not say where the gripper starts relative to the object, and it matters:

- `RestrictedFetchPush-v4`: the gripper starts *between* the object (12 cm to one side) and
  the goal segment (15 cm to the other side), so the object is 27 cm from its goals and the
  gripper has to go round it first; a gripper moving at random pushes it away from them.
- `RestrictedFetchPushStraight-v4`: the object starts just ahead of the gripper (4 cm), and
  the goals lie 23 cm further on, so pushing straight ahead is the way; only the distance of
  the goals is restricted.

A scripted pusher (`bench/scripted_push.py`) reaches the goals of both within 50 steps.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium_robotics.envs.fetch.push import MujocoFetchPushEnv

RESTRICTED_PUSH_ID = "RestrictedFetchPush-v4"
RESTRICTED_PUSH_STRAIGHT_ID = "RestrictedFetchPushStraight-v4"


class RestrictedFetchPushEnv(MujocoFetchPushEnv):
    def __init__(
        self,
        object_offset: tuple[float, float] = (0.0, -0.12),
        goal_y_offset: float = 0.15,
        goal_x_half_width: float = 0.10,
        **kwargs,
    ) -> None:
        """Offsets are relative to the gripper's initial xy. Defaults: object 12 cm to one
        side, goals on a 20 cm segment 15 cm to the other side (27 cm = 5+ block widths)."""
        self.object_offset = np.asarray(object_offset, np.float64)
        self.goal_y_offset = goal_y_offset
        self.goal_x_half_width = goal_x_half_width
        super().__init__(**kwargs)

    def _reset_sim(self) -> bool:
        super()._reset_sim()
        qpos = self._utils.get_joint_qpos(self.model, self.data, "object0:joint")
        qpos[:2] = self.initial_gripper_xpos[:2] + self.object_offset
        self._utils.set_joint_qpos(self.model, self.data, "object0:joint", qpos)
        self._mujoco.mj_forward(self.model, self.data)
        return True

    def _sample_goal(self) -> np.ndarray:
        goal = self.initial_gripper_xpos[:3].copy()
        goal[0] += self.np_random.uniform(-self.goal_x_half_width, self.goal_x_half_width)
        goal[1] += self.goal_y_offset
        goal[2] = self.height_offset
        return goal


_GEOMETRIES = {
    RESTRICTED_PUSH_ID: {},
    # Object 4 cm ahead of the gripper (the block's half-width plus a gap), goals 27 cm ahead
    # of the gripper: 23 cm from the object, and 8 cm short of the table's edge (y = 1.10).
    RESTRICTED_PUSH_STRAIGHT_ID: {"object_offset": (0.0, 0.04), "goal_y_offset": 0.27},
}
for _env_id, _geometry in _GEOMETRIES.items():
    if _env_id not in gym.registry:
        gym.register(
            id=_env_id,
            entry_point="agent_worker.restricted_push:RestrictedFetchPushEnv",
            max_episode_steps=50,
            kwargs={"reward_type": "sparse", **_geometry},
        )
