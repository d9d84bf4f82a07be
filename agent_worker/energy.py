"""Energy-Based Prioritisation (Zhao & Tresp 2018, the paper's HER+EBP baseline), as pure numpy.

An episode's energy is what the agent did to the object: at every step the increase of its potential
energy m g (z_t - z_0) plus its kinetic energy 0.5 m |v_t|^2 (v from the achieved goal's change over
dt = 0.04 s), plus for position + quaternion goals (the Hand) a rotational 0.5 |w_t|^2 with w the angle
turned per second (unit inertia: the authors' code weighs it in by hand too). Each step's increase is
clipped to [0, clip_energy] (0.5 for Fetch, 2.5 for Hand, the authors' values), and the episode's
energy is their sum. Replay then draws episodes with probability proportional to
energy^(1 / (temperature + 0.01)) (temperature 1).

An episode whose object never moves has energy 0, so the authors never replay it once any episode has
energy; we do the same, and while every stored episode has energy 0 (early in training, before the
object has ever been touched) episodes are drawn uniformly instead of not at all.
"""

from __future__ import annotations

import numpy as np

from hp_common.goal_geometry import rotation_angle

DT = 0.04  # seconds per env step of Fetch and Hand (the authors' delta_t)
GRAVITY = 9.81
MASS = 1.0


def trajectory_energy(
    achieved_goals: np.ndarray,
    clip_energy: float,
    position_dims: int = 3,
    dt: float = DT,
    w_potential: float = 1.0,
    w_kinetic: float = 1.0,
    w_rotational: float = 1.0,
) -> float:
    """Energy of one episode from its (T+1, goal_dim) achieved goals. The goal's first `position_dims`
    numbers are the object's position (its last is the height, when there are 3); any numbers after them
    are a unit quaternion."""
    ag = np.asarray(achieved_goals, np.float64)
    if len(ag) < 2:
        return 0.0
    pos = ag[:, :position_dims]
    height = pos[1:, 2] - pos[0, 2] if position_dims >= 3 else np.zeros(len(ag) - 1)
    velocity = np.diff(pos, axis=0) / dt
    total = w_potential * MASS * GRAVITY * height + w_kinetic * 0.5 * MASS * np.sum(velocity**2, axis=1)
    if ag.shape[1] > position_dims:
        spin = rotation_angle(ag[1:, position_dims:], ag[:-1, position_dims:]) / dt
        total = total + w_rotational * 0.5 * spin**2
    per_step = np.concatenate([total[:1], np.diff(total)])  # each step's increase (the first: from rest)
    return float(np.clip(per_step, 0.0, clip_energy).sum())


def replay_probabilities(energies: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """Probability of replaying each episode: proportional to energy^(1 / (temperature + 0.01)); uniform
    while every energy is 0."""
    e = np.asarray(energies, np.float64)
    weights = np.power(np.maximum(e, 0.0), 1.0 / (temperature + 0.01))
    total = weights.sum()
    if not np.isfinite(total) or total <= 0.0:
        return np.full(len(e), 1.0 / len(e))
    return weights / total
