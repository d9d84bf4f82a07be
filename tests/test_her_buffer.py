"""HER replay: future goals come from the same episode at or after t, rewards are
recomputed through compute_reward, and ring overwrites never mix episodes."""

import numpy as np
import pytest

from agent_worker.her_buffer import Episode, GoalStrategy, HerReplayBuffer, her_future_p, sample_her_indices


def fetch_like_reward(achieved, desired, info, threshold=0.05):
    return -(np.linalg.norm(achieved - desired, axis=-1) > threshold).astype(np.float32)


def marked_episode(marker: float, T: int = 10, goal_dim: int = 3) -> Episode:
    """Every value encodes (episode marker, time step) so a sample can be traced back."""
    t = np.arange(T + 1, dtype=np.float32)
    obs = np.stack([np.full(T + 1, marker, np.float32), t], axis=1)
    ag = np.stack([np.full(T + 1, marker, np.float32), t, np.zeros(T + 1, np.float32)], axis=1)[:, :goal_dim]
    desired = np.tile(np.array([marker, 1000.0, 0.0], np.float32)[:goal_dim], (T, 1))
    actions = np.stack([np.full(T, marker, np.float32), t[:-1]], axis=1)
    return Episode(obs, ag, desired, actions)


def test_future_indices_stay_in_episode_and_after_t():
    rng = np.random.default_rng(0)
    lengths = np.array([50, 7, 1, 23])
    ep, t, gi, relabel = sample_her_indices(rng, lengths, 20_000, relabel_p=0.8)
    assert (t >= 0).all() and (t < lengths[ep]).all()
    assert (gi >= t + 1).all() and (gi <= lengths[ep]).all()
    assert abs(relabel.mean() - 0.8) < 0.02
    # Every future offset is possible, including the transition's own outcome (t + 1)
    # and the episode's last achieved goal.
    long = ep == 0
    assert (gi[long] == t[long] + 1).any() and (gi[long] == 50).any()


def test_replay_k_to_relabel_share():
    assert her_future_p(4) == pytest.approx(0.8)
    assert her_future_p(0) == 0.0


def test_sampled_transitions_and_goals_come_from_one_episode():
    buf = HerReplayBuffer(100, 10, obs_dim=2, goal_dim=3, action_dim=2, compute_reward=fetch_like_reward, seed=1)
    for m in range(5):
        buf.add(marked_episode(float(m)))
    b = buf.sample(4096)
    marker = b["obs"][:, 0]
    assert (b["next_obs"][:, 0] == marker).all()
    assert (b["actions"][:, 0] == marker).all()
    assert (b["goals"][:, 0] == marker).all()  # relabelled (ag) or original (desired): same marker
    t = b["obs"][:, 1]
    assert (b["next_obs"][:, 1] == t + 1).all()
    relabelled = b["goals"][:, 1] != 1000.0
    assert (b["goals"][relabelled, 1] >= t[relabelled] + 1).all()
    assert 0.75 < relabelled.mean() < 0.85


def test_rewards_recomputed_with_compute_reward_after_relabelling():
    calls = []

    def reward(achieved, desired, info):
        calls.append(achieved.shape)
        return fetch_like_reward(achieved, desired, info)

    buf = HerReplayBuffer(100, 10, 2, 3, 2, compute_reward=reward, seed=2)
    buf.add(marked_episode(0.0))
    b = buf.sample(512)
    assert calls == [(512, 3)]  # one vectorised call per batch
    t = b["obs"][:, 1]
    next_ag = np.stack([np.zeros_like(t), t + 1, np.zeros_like(t)], axis=1)
    np.testing.assert_array_equal(b["rewards"], fetch_like_reward(next_ag, b["goals"], None))
    # The relabelled goal equal to the outcome itself is a success (reward 0); the
    # original goal (1000 units away) never is.
    outcome = b["goals"][:, 1] == t + 1
    assert (b["rewards"][outcome] == 0).all() and outcome.any()
    assert (b["rewards"][b["goals"][:, 1] == 1000.0] == -1).all()


def test_ring_overwrites_oldest_episodes_whole():
    buf = HerReplayBuffer(30, 10, 2, 3, 2, compute_reward=fetch_like_reward, seed=3)  # 3 episode rows
    assert buf.capacity == 3
    for m in range(5):
        buf.add(marked_episode(float(m)))
    assert buf.n_episodes == 3 and buf.episodes_stored == 5
    assert sorted(np.unique(buf.sample(2000)["obs"][:, 0]).tolist()) == [2.0, 3.0, 4.0]


def test_short_episode_overwriting_long_one_is_never_read_past_its_end():
    buf = HerReplayBuffer(10, 10, 2, 3, 2, compute_reward=fetch_like_reward, seed=4)  # one row
    buf.add(marked_episode(1.0, T=10))
    buf.add(marked_episode(2.0, T=4))
    b = buf.sample(2000)
    assert (b["obs"][:, 0] == 2.0).all()
    assert b["obs"][:, 1].max() <= 3 and b["next_obs"][:, 1].max() <= 4
    assert (b["goals"][:, 0] == 2.0).all()


def test_final_and_none_strategies():
    for strategy, expect_relabelled in ((GoalStrategy.FINAL, True), (GoalStrategy.NONE, False)):
        buf = HerReplayBuffer(100, 10, 2, 3, 2, compute_reward=fetch_like_reward, strategy=strategy, seed=5)
        buf.add(marked_episode(0.0))
        g = buf.sample(1000)["goals"]
        relabelled = g[:, 1] != 1000.0
        assert relabelled.any() == expect_relabelled
        if expect_relabelled:
            assert (g[relabelled, 1] == 10).all()


def test_state_dict_round_trip_preserves_samples():
    a = HerReplayBuffer(50, 10, 2, 3, 2, compute_reward=fetch_like_reward, seed=6)
    for m in range(7):
        a.add(marked_episode(float(m)))
    b = HerReplayBuffer(50, 10, 2, 3, 2, compute_reward=fetch_like_reward, seed=6)
    b.load_state_dict(a.state_dict())
    b.rng.bit_generator.state = a.rng.bit_generator.state
    assert (b.n_episodes, b.next_row, b.episodes_stored) == (a.n_episodes, a.next_row, a.episodes_stored)
    sample_a, sample_b = a.sample(64), b.sample(64)
    for key, value in sample_a.items():
        np.testing.assert_array_equal(value, sample_b[key])


def test_rejects_episode_longer_than_time_limit():
    buf = HerReplayBuffer(100, 10, 2, 3, 2, compute_reward=fetch_like_reward)
    with pytest.raises(ValueError):
        buf.add(marked_episode(0.0, T=11))


def test_only_the_last_transition_of_a_terminal_episode_is_done_and_the_flag_survives_a_checkpoint():
    buf = HerReplayBuffer(60, 10, 2, 3, 2, compute_reward=fetch_like_reward, seed=7)
    buf.add(marked_episode(0.0))
    assert "dones" not in buf.sample(64)  # no terminal episode stored: every step bootstraps, as before
    ended = marked_episode(1.0, T=6)
    ended.terminal = True
    buf.add(ended)
    batch = buf.sample(4_000)
    episode, t = batch["obs"][:, 0], batch["obs"][:, 1]
    done = batch["dones"] == 1.0
    assert (done == ((episode == 1.0) & (t == 5))).all()  # the step into the terminal state, and only it
    assert done.any() and ((episode == 0.0) & (t == 9)).any()  # the other episode's last step is a time limit
    restored = HerReplayBuffer(60, 10, 2, 3, 2, compute_reward=fetch_like_reward, seed=7)
    restored.load_state_dict(buf.state_dict())
    assert restored.terminal[:2].tolist() == [False, True]
    old = {k: v for k, v in buf.state_dict().items() if k != "terminal"}  # a checkpoint from before the flag
    restored.load_state_dict(old)
    assert not restored.terminal.any()
    for marker in range(2, 8):  # a ring of 6 rows: the sixth of these lands on row 1, the terminal episode's
        buf.add(marked_episode(float(marker)))
    assert not buf.terminal.any() and "dones" not in buf.sample(64)
