"""Restricted FetchPush (paper Fig. 3(c), Sec. 5.3), registered as `RestrictedFetchPush-v4`.

The object always starts at one fixed spot, and goals are drawn on a line segment several
object widths (the block is 5 cm wide) away from it. HER's relabelled goals then all lie
near the start, far from every desired goal, so uniform task goals no longer do the
exploring for it. Everything else (robot, reward, 50-step limit) is FetchPush-v4.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium_robotics.envs.fetch.push import MujocoFetchPushEnv

RESTRICTED_PUSH_ID = "RestrictedFetchPush-v4"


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


if RESTRICTED_PUSH_ID not in gym.registry:
    gym.register(
        id=RESTRICTED_PUSH_ID,
        entry_point="agent_worker.restricted_push:RestrictedFetchPushEnv",
        max_episode_steps=50,
        kwargs={"reward_type": "sparse"},
    )
