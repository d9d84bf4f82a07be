"""Episode replay buffer with HER `future` relabelling (Stable-Baselines3-style).

Episodes are stored whole, one row each, in a ring of `capacity` rows, each with its own
length. Overwriting a row replaces the episode completely, so a sample never mixes two
episodes. Rewards are not stored: they are recomputed for every sampled batch in one
vectorised `compute_reward` call, after relabelling.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agent_worker.energy import replay_probabilities, trajectory_energy

ComputeReward = Callable[[np.ndarray, np.ndarray, object], np.ndarray]


class Prioritize(str, enum.Enum):
    """Which stored episodes replay draws (HER samples episodes uniformly)."""

    NONE = "none"  # uniformly
    ENERGY = "energy"  # by trajectory energy (HER+EBP, agent_worker/energy.py)


class GoalStrategy(str, enum.Enum):
    """How relabelled goals are chosen (HER paper, Sec. 4.5)."""

    FUTURE = "future"  # an achieved goal of the same episode, at or after the next step
    FINAL = "final"  # the episode's last achieved goal
    NONE = "none"  # no relabelling: plain DDPG on the desired goals


@dataclass
class Episode:
    """One finished episode. T = number of actions taken."""

    obs: np.ndarray  # (T+1, obs_dim)
    achieved_goals: np.ndarray  # (T+1, goal_dim)
    desired_goals: np.ndarray  # (T, goal_dim): the goal each transition is stored with
    actions: np.ndarray  # (T, action_dim)
    # The last step ended in a terminal state (the env's `terminated`, not a time limit): no value follows it.
    terminal: bool = False

    def __len__(self) -> int:
        return len(self.actions)


def her_future_p(replay_k: int) -> float:
    """Share of relabelled transitions for replay_k (4 -> 0.8)."""
    return 1.0 - 1.0 / (1.0 + replay_k)


def sample_her_indices(
    rng: np.random.Generator,
    lengths: np.ndarray,
    batch_size: int,
    relabel_p: float,
    strategy: GoalStrategy = GoalStrategy.FUTURE,
    episode_p: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pick transitions and their relabelled goals.

    `lengths` holds the length of every *valid* episode row (rows 0..n-1). Returns
    (episode, t, goal_index, relabelled) where transition t of an episode goes from
    obs[t] to obs[t+1], and goal_index indexes that episode's achieved goals (T+1 of them).
    For `future`, goal_index is uniform in [t+1, T]: an achieved goal at or after the
    transition's outcome, so the relabelled reward of the last step is always a success.
    Episodes are drawn uniformly, or with the probabilities `episode_p` (one per valid row).
    """
    n = len(lengths)
    episode = rng.integers(0, n, size=batch_size) if episode_p is None else rng.choice(n, size=batch_size, p=episode_p)
    ep_len = lengths[episode]
    t = (rng.random(batch_size) * ep_len).astype(np.int64)
    relabelled = rng.random(batch_size) < relabel_p
    if strategy is GoalStrategy.FUTURE:
        offset = (rng.random(batch_size) * (ep_len - t)).astype(np.int64)  # 0 .. T-1-t
        goal_index = t + 1 + offset
    elif strategy is GoalStrategy.FINAL:
        goal_index = ep_len.copy()
    else:
        relabelled[:] = False
        goal_index = t + 1
    return episode, t, goal_index, relabelled


class HerReplayBuffer:
    def __init__(
        self,
        capacity_transitions: int,
        max_episode_steps: int,
        obs_dim: int,
        goal_dim: int,
        action_dim: int,
        compute_reward: ComputeReward,
        replay_k: int = 4,
        strategy: GoalStrategy = GoalStrategy.FUTURE,
        seed: int | None = None,
        prioritize: Prioritize = Prioritize.NONE,
        clip_energy: float = 0.5,
        energy_temperature: float = 1.0,
        position_dims: int = 3,
    ) -> None:
        """`prioritize`, `clip_energy`, `energy_temperature`: HER+EBP's episode priorities; `position_dims`: the
        goal's leading numbers that are the object's position (the rest, if any, a quaternion)."""
        self.T = max_episode_steps
        self.capacity = max(1, capacity_transitions // max_episode_steps)
        self.compute_reward = compute_reward
        self.relabel_p = her_future_p(replay_k)
        self.strategy = GoalStrategy(strategy)
        self.rng = np.random.default_rng(seed)
        T, C = self.T, self.capacity
        self.obs = np.zeros((C, T + 1, obs_dim), np.float32)
        self.achieved_goals = np.zeros((C, T + 1, goal_dim), np.float32)
        self.desired_goals = np.zeros((C, T, goal_dim), np.float32)
        self.actions = np.zeros((C, T, action_dim), np.float32)
        self.lengths = np.zeros(C, np.int64)
        self.terminal = np.zeros(C, bool)  # each row's last transition ends in a terminal state
        self.prioritize = Prioritize(prioritize)
        self.clip_energy = clip_energy
        self.energy_temperature = energy_temperature
        self.position_dims = position_dims
        self.energies = np.zeros(C, np.float64)  # each row's trajectory energy (kept with EBP only)
        self.next_row = 0
        self.n_episodes = 0  # valid rows: 0..n_episodes-1
        self.episodes_stored = 0  # ever stored

    @property
    def n_transitions(self) -> int:
        return int(self.lengths[: self.n_episodes].sum())

    def add(self, episode: Episode) -> None:
        n = len(episode)
        if not 1 <= n <= self.T:
            raise ValueError(f"episode length {n} outside [1, {self.T}]")
        row = self.next_row
        # Zero the whole row first: a shorter episode must not inherit a longer one's tail.
        self.lengths[row] = 0
        self.obs[row] = 0
        self.achieved_goals[row] = 0
        self.obs[row, : n + 1] = episode.obs
        self.achieved_goals[row, : n + 1] = episode.achieved_goals
        self.desired_goals[row, :n] = episode.desired_goals
        self.actions[row, :n] = episode.actions
        self.lengths[row] = n
        self.terminal[row] = episode.terminal
        if self.prioritize is Prioritize.ENERGY:
            self.energies[row] = self._energy(episode.achieved_goals)
        self.next_row = (row + 1) % self.capacity
        self.n_episodes = min(self.n_episodes + 1, self.capacity)
        self.episodes_stored += 1

    def sample(self, batch_size: int) -> dict[str, np.ndarray]:
        if self.n_episodes == 0:
            raise RuntimeError("cannot sample from an empty buffer")
        episode_p = None
        if self.prioritize is Prioritize.ENERGY:
            episode_p = replay_probabilities(self.energies[: self.n_episodes], self.energy_temperature)
        ep, t, gi, relabel = sample_her_indices(
            self.rng, self.lengths[: self.n_episodes], batch_size, self.relabel_p, self.strategy, episode_p
        )
        return self._gather(ep, t, gi, relabel)

    def _energy(self, achieved_goals: np.ndarray) -> float:
        return trajectory_energy(achieved_goals, self.clip_energy, self.position_dims)

    def sample_from(self, episodes: list[Episode], batch_size: int) -> dict[str, np.ndarray]:
        """HER-relabelled transitions from just these episodes (normaliser statistics)."""
        lengths = np.array([len(e) for e in episodes], np.int64)
        ep, t, gi, relabel = sample_her_indices(self.rng, lengths, batch_size, self.relabel_p, self.strategy)
        obs = np.stack([_pad(e.obs, self.T + 1) for e in episodes])
        ag = np.stack([_pad(e.achieved_goals, self.T + 1) for e in episodes])
        g = np.stack([_pad(e.desired_goals, self.T) for e in episodes])
        goals = np.where(relabel[:, None], ag[ep, gi], g[ep, t])
        return {"obs": obs[ep, t], "goals": goals}

    def _gather(self, ep: np.ndarray, t: np.ndarray, gi: np.ndarray, relabel: np.ndarray) -> dict[str, np.ndarray]:
        goals = np.where(relabel[:, None], self.achieved_goals[ep, gi], self.desired_goals[ep, t])
        next_ag = self.achieved_goals[ep, t + 1]
        rewards = np.asarray(self.compute_reward(next_ag, goals, None), np.float32).reshape(-1)
        batch = {
            "obs": self.obs[ep, t],
            "next_obs": self.obs[ep, t + 1],
            "goals": goals,
            "actions": self.actions[ep, t],
            "rewards": rewards,
        }
        if self.terminal[: self.n_episodes].any():  # only then: a batch without "dones" bootstraps every step
            batch["dones"] = (self.terminal[ep] & (t == self.lengths[ep] - 1)).astype(np.float32)
        return batch

    def state_dict(self) -> dict[str, np.ndarray]:
        n = self.n_episodes
        return {
            "obs": self.obs[:n],
            "achieved_goals": self.achieved_goals[:n],
            "desired_goals": self.desired_goals[:n],
            "actions": self.actions[:n],
            "lengths": self.lengths[:n],
            "terminal": self.terminal[:n],
            "counters": np.array([self.next_row, self.n_episodes, self.episodes_stored], np.int64),
        }

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        n = len(state["lengths"])
        if n > self.capacity or state["obs"].shape[1:] != self.obs.shape[1:]:
            raise ValueError("replay buffer checkpoint does not match this buffer's shape")
        for name in ("obs", "achieved_goals", "desired_goals", "actions", "lengths"):
            getattr(self, name)[:n] = state[name]
        self.terminal[:] = False  # a checkpoint from before terminal flags: no episode of it ended in one
        self.terminal[:n] = state.get("terminal", False)
        self.next_row, self.n_episodes, self.episodes_stored = (int(x) for x in state["counters"])
        if self.prioritize is Prioritize.ENERGY:  # recomputed, so a checkpoint of any run can be resumed with EBP
            for row in range(n):
                self.energies[row] = self._energy(self.achieved_goals[row, : self.lengths[row] + 1])


def _pad(x: np.ndarray, rows: int) -> np.ndarray:
    if len(x) == rows:
        return x
    out = np.zeros((rows, *x.shape[1:]), x.dtype)
    out[: len(x)] = x
    return out
