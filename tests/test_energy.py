"""HER+EBP's trajectory energy and energy-prioritised replay, on hand-made trajectories. Pure numpy."""

import numpy as np
import pytest

from agent_worker.energy import DT, GRAVITY, replay_probabilities, trajectory_energy
from agent_worker.her_buffer import Episode, HerReplayBuffer, Prioritize


def still(T=10, z=0.42):
    return np.tile([1.3, 0.7, z], (T + 1, 1))


def test_an_object_that_never_moves_has_no_energy():
    assert trajectory_energy(still(), clip_energy=0.5) == 0.0


def test_a_lift_counts_its_potential_energy_step_by_step_clipped():
    ag = still(10)
    ag[:, 2] += np.linspace(0, 0.02, 11)  # 2 mm per step: 0.0196 J of potential, 0.00125 J of motion
    per_step = GRAVITY * 0.002 + 0.5 * (0.002 / DT) ** 2  # the first step's increase, from rest
    expected = per_step + 9 * GRAVITY * 0.002  # then constant speed: only the height keeps adding
    assert trajectory_energy(ag, clip_energy=10.0) == pytest.approx(expected)
    assert trajectory_energy(ag, clip_energy=0.01) == pytest.approx(10 * 0.01)  # every step clipped at 0.01
    falling = ag[::-1].copy()
    assert trajectory_energy(falling, clip_energy=10.0) == 0.0  # every step loses more height than it gains speed


def test_a_push_counts_the_kinetic_energy_of_each_acceleration():
    ag = still(4)
    ag[:, 0] += [0.0, 0.01, 0.03, 0.05, 0.05]  # speeds 0.25, 0.5, 0.5, 0 m/s
    kinetic = 0.5 * np.array([0.25, 0.5, 0.5, 0.0]) ** 2
    increases = np.clip(np.diff(np.concatenate([[0.0], kinetic])), 0, None)
    assert trajectory_energy(ag, clip_energy=10.0) == pytest.approx(increases.sum())


def test_a_turn_counts_rotational_energy_and_minus_q_is_no_turn():
    t = np.linspace(0, 0.4, 5)[:, None]  # 0.1 rad per step about z, position still
    quats = np.concatenate([np.cos(t / 2), 0 * t, 0 * t, np.sin(t / 2)], axis=1)
    ag = np.concatenate([still(4), quats], axis=1)
    assert trajectory_energy(ag, clip_energy=10.0) == pytest.approx(0.5 * (0.1 / DT) ** 2)  # spun up once
    flipped = ag.copy()
    flipped[2:, 3:] = quats[0] * -1.0  # stays at the start orientation, written as -q from step 2
    flipped[1, 3:] = quats[0]
    assert trajectory_energy(flipped, clip_energy=10.0) == 0.0


def test_replay_probabilities_follow_the_power_of_the_energy():
    p = replay_probabilities(np.array([0.0, 1.0, 3.0]), temperature=1.0)
    w = np.array([0.0, 1.0, 3.0 ** (1 / 1.01)])
    np.testing.assert_allclose(p, w / w.sum())
    np.testing.assert_allclose(replay_probabilities(np.zeros(4)), 0.25)  # nothing moved yet: uniform


def test_the_buffer_replays_episodes_in_proportion_to_their_energy():
    T = 10
    buf = HerReplayBuffer(
        100 * T,
        T,
        obs_dim=2,
        goal_dim=3,
        action_dim=1,
        compute_reward=lambda a, g, i: -(np.linalg.norm(a - g, axis=-1) > 0.05).astype(np.float32),
        seed=0,
        prioritize=Prioritize.ENERGY,
        clip_energy=10.0,
    )
    pushes = [still(T)]  # no energy: never replayed once others have some
    for speed in (0.01, 0.02):
        ag = still(T)
        ag[1:, 0] += speed
        pushes.append(ag)
    for i, ag in enumerate(pushes):
        buf.add(
            Episode(
                obs=np.full((T + 1, 2), float(i), np.float32),
                achieved_goals=ag.astype(np.float32),
                desired_goals=np.zeros((T, 3), np.float32),
                actions=np.zeros((T, 1), np.float32),
            )
        )
    energies = buf.energies[:3]
    assert energies[0] == 0.0 and energies[2] == pytest.approx(
        4 * energies[1], rel=1e-4
    )  # twice the speed, 4 x the energy
    drawn = buf.sample(20_000)["obs"][:, 0].astype(int)
    share = np.bincount(drawn, minlength=3) / len(drawn)
    expected = replay_probabilities(energies)
    assert share[0] == 0.0 and np.allclose(share, expected, atol=0.01)
    uniform = HerReplayBuffer(100 * T, T, 2, 3, 1, buf.compute_reward, seed=0)
    for i, ag in enumerate(pushes):
        uniform.add(
            Episode(
                obs=np.full((T + 1, 2), float(i), np.float32),
                achieved_goals=ag.astype(np.float32),
                desired_goals=np.zeros((T, 3), np.float32),
                actions=np.zeros((T, 1), np.float32),
            )
        )
    assert np.allclose(np.bincount(uniform.sample(20_000)["obs"][:, 0].astype(int)) / 20_000, 1 / 3, atol=0.02)
    # A checkpoint restores the priorities.
    again = HerReplayBuffer(
        100 * T, T, 2, 3, 1, buf.compute_reward, seed=0, prioritize=Prioritize.ENERGY, clip_energy=10.0
    )
    again.load_state_dict(buf.state_dict())
    np.testing.assert_allclose(again.energies[:3], energies)


def test_a_worker_trains_with_energy_prioritised_replay():
    from agent_worker.config import WorkerConfig
    from agent_worker.ddpg import DDPGHyperParams
    from agent_worker.loop import Worker

    w = Worker(
        WorkerConfig(
            env="FetchPickAndPlace-v4",
            prioritize=Prioritize.ENERGY,
            cycles=3,
            updates=2,
            batch_size=16,
            test_episodes=2,
            progress=False,
            tensorboard=False,
            ddpg=DDPGHyperParams(hidden=16),
            buffer_size=10_000,
        )
    )
    assert w.buffer.prioritize is Prioritize.ENERGY and w.buffer.clip_energy == 0.5  # the authors' value for Fetch
    metrics = w.train_epoch()
    n = w.buffer.n_episodes
    assert n == 6 and metrics["episodes"] == 6
    expected = [trajectory_energy(w.buffer.achieved_goals[r, : w.buffer.lengths[r] + 1], 0.5) for r in range(n)]
    np.testing.assert_allclose(w.buffer.energies[:n], expected)
