"""Agent worker: DDPG + HER on gymnasium-robotics goal envs, optionally guided by the HP planner service."""
