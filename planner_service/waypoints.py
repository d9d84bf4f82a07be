"""Hindsight waypoint sampling (paper Sec. 3.2.2). Pure numpy. (Which trajectories qualify is the goal
geometry's `moved`: hp_common.goal_geometry.)"""

from __future__ import annotations

import numpy as np

from hp_common.goal_geometry import GoalGeometry, goal_errors, reached


def time_sample_indices(T: int, k: int) -> np.ndarray:
    """Indices of k waypoints at equal time intervals T/(k+1), excluding the start (0) and the end (T)."""
    if T < 1 or k < 1:
        raise ValueError(f"need T >= 1 and k >= 1, got T={T}, k={k}")
    idx = np.floor(np.arange(1, k + 1) * T / (k + 1) + 1e-9).astype(np.int64)
    return np.clip(idx, 0, T)


def time_sample(achieved_goals: np.ndarray, k: int) -> np.ndarray:
    """(k, d) waypoints from an (T+1, d) achieved-goal sequence, at equal time intervals."""
    ag = np.asarray(achieved_goals)
    return ag[time_sample_indices(ag.shape[0] - 1, k)]


def route_sample_indices(achieved_goals: np.ndarray, k: int) -> np.ndarray:
    """Cut the goal-space path length into k+1 equal parts; for each of the k inner cuts take the first step
    whose cumulative path length reaches it. A path of zero length gives time-sample indices."""
    ag = np.asarray(achieved_goals, dtype=np.float64)
    T = ag.shape[0] - 1
    if T < 1 or k < 1:
        raise ValueError(f"need T >= 1 and k >= 1, got T={T}, k={k}")
    seg = np.linalg.norm(np.diff(ag, axis=0), axis=-1)  # (T,) delta_t credited to action t
    cum = np.concatenate([[0.0], np.cumsum(seg)])  # cum[i] = path length from step 0 to step i
    total = cum[-1]
    if total <= 0.0:
        return time_sample_indices(T, k)
    cuts = total * np.arange(1, k + 1) / (k + 1)
    idx = np.searchsorted(cum, cuts - 1e-12 * total, side="left")  # first i with cum[i] >= cut
    return np.clip(idx, 0, T).astype(np.int64)


def route_sample(achieved_goals: np.ndarray, k: int) -> np.ndarray:
    ag = np.asarray(achieved_goals)
    return ag[route_sample_indices(ag, k)]


def sample_waypoints(achieved_goals: np.ndarray, k: int, strategy: str) -> np.ndarray:
    if strategy == "time":
        return time_sample(achieved_goals, k)
    if strategy == "route":
        return route_sample(achieved_goals, k)
    raise ValueError(f"unknown waypoint strategy {strategy!r} (time or route)")


def label_row(achieved_goals: np.ndarray, k: int, strategy: str) -> np.ndarray:
    """(k+2, d) training row: [start = ag[0], destination = ag[-1], k waypoints]."""
    ag = np.asarray(achieved_goals, dtype=np.float32)
    return np.concatenate([ag[:1], ag[-1:], sample_waypoints(ag, k, strategy).astype(np.float32)], axis=0)


def completion_step(achieved_goals: np.ndarray, geometry: GoalGeometry) -> int:
    """The first step at which the episode's final achieved goal is reached, within the task's thresholds
    (delta, not the loosened 2 x delta); at least 1."""
    ag = np.asarray(achieved_goals, dtype=np.float64)
    at_end = reached(ag, ag[-1], geometry, factor=1.0)  # at_end[-1] is true: argmax finds the first
    return max(int(np.argmax(at_end)), 1)


def rho(achieved_goals: np.ndarray, geometry: GoalGeometry) -> float:
    """Eq. 6 weight: how far the episode got from its start, over its completion time (the paper: "the distance
    between start and termination divided by completion time", the agility of the agent), so an episode that
    arrives and then waits is weighted by when it arrived. For position + quaternion goals an orientation
    change counts in position units, one rotation threshold as one distance threshold."""
    ag = np.asarray(achieved_goals, dtype=np.float64)
    distance, angle = goal_errors(ag[-1], ag[0], geometry)
    if geometry.has_rotation:
        distance = distance + angle * geometry.distance_threshold / geometry.rotation_threshold
    return float(distance) / completion_step(ag, geometry)
