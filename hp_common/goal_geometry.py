"""What "reached" and "moved" mean for a task's goals, as pure numpy, for both sides.

A goal is a position (Fetch: 3 numbers, mazes: 2), optionally followed by a unit quaternion (w, x, y, z)
(Hand: 3 + 4). Positions compare by Euclidean distance. Orientations compare by the angle of the rotation
between them, 2 * arccos(|<q_a, q_b>|): q and -q are the same orientation, so the angle is never above pi.
The Hand env's own success test uses 2 * arccos(w of q_a * conj(q_b)) without the absolute value, which
calls q against -q a 2 pi error; test success stays the env's verdict, so an orientation the planner or
the agent reaches "from the other side" of the double cover counts here and not there.

Quaternions the planner learns from and answers with are put in one sign convention (`canonical`: w >= 0),
so that the same orientation is always the same numbers to the network.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GoalGeometry:
    position_dims: int
    """Leading goal coordinates that are a position; the rest (if any) is a unit quaternion (w, x, y, z)."""
    distance_threshold: float
    """Position success radius (Fetch 0.05, mazes 0.45, Hand 0.01)."""
    rotation_threshold: float | None = None
    """Orientation success angle in radians (Hand 0.1); None for goals without a quaternion."""
    ignore_position: bool = False
    """The task judges orientation only (the Hand's RotateZ / Parallel / XYZ tasks): position never counts."""

    @property
    def has_rotation(self) -> bool:
        return self.rotation_threshold is not None

    @classmethod
    def for_goal_size(
        cls,
        goal_dim: int,
        distance_threshold: float,
        rotation_threshold: float | None = None,
        ignore_position: bool = False,
    ) -> GoalGeometry:
        """7-D goals with a rotation threshold are position + quaternion; anything else is a position."""
        if rotation_threshold is not None and goal_dim == 7:
            return cls(3, distance_threshold, rotation_threshold, ignore_position)
        return cls(goal_dim, distance_threshold)


def rotation_angle(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Angle in radians of the rotation from q_b to q_a, in [0, pi]; q and -q are the same orientation.
    Batched over leading axes; the quaternions need not be exactly unit."""
    q_a = np.asarray(q_a, np.float64)
    q_b = np.asarray(q_b, np.float64)
    na = np.linalg.norm(q_a, axis=-1)
    nb = np.linalg.norm(q_b, axis=-1)
    dot = np.abs(np.sum(q_a * q_b, axis=-1)) / np.maximum(na * nb, 1e-12)
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def goal_errors(a: np.ndarray, b: np.ndarray, geometry: GoalGeometry) -> tuple[np.ndarray, np.ndarray]:
    """(position distance, rotation angle) between goals a and b, batched; the angle is 0 for goals without
    a quaternion, and the distance 0 where the task ignores position."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    p = geometry.position_dims
    distance = np.linalg.norm(a[..., :p] - b[..., :p], axis=-1)
    if geometry.ignore_position:
        distance = np.zeros_like(distance)
    angle = rotation_angle(a[..., p:], b[..., p:]) if geometry.has_rotation else np.zeros_like(distance)
    return distance, angle


def reached(a: np.ndarray, b: np.ndarray, geometry: GoalGeometry, factor: float = 1.0) -> np.ndarray:
    """Whether goal a is within `factor` x the task's thresholds of goal b (position and orientation both)."""
    distance, angle = goal_errors(a, b, geometry)
    ok = distance <= factor * geometry.distance_threshold
    if geometry.has_rotation:
        ok &= angle <= factor * geometry.rotation_threshold
    return ok


def moved(achieved_goals: np.ndarray, geometry: GoalGeometry, factor: float = 2.0) -> bool:
    """Whether a trajectory of achieved goals ever got further than `factor` x the thresholds from its start:
    moved by more than factor x the radius, or turned by more than factor x the angle."""
    ag = np.asarray(achieved_goals, np.float64)
    distance, angle = goal_errors(ag, ag[:1], geometry)
    far = distance.max() > factor * geometry.distance_threshold
    if geometry.has_rotation:
        far |= angle.max() > factor * geometry.rotation_threshold
    return bool(far)


def canonical(goals: np.ndarray, geometry: GoalGeometry) -> np.ndarray:
    """The goals with their quaternion part (the numbers after the position) unit length and w >= 0, the sign
    convention of the planner's labels and plans; a zero quaternion becomes the identity. Goals that are a
    position only are returned as they are (as float32)."""
    out = np.array(goals, np.float32, copy=True)
    p = geometry.position_dims
    if out.shape[-1] <= p:
        return out
    q = out[..., p:]
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(norm > 1e-8, q / np.maximum(norm, 1e-8), np.array([1, 0, 0, 0], np.float32))
    out[..., p:] = np.where(q[..., :1] < 0, -q, q)
    return out
