"""Normaliser statistics, polyak averaging, TD-target clipping and action bounds."""

import copy

import numpy as np
import pytest
import torch

from agent_worker.ddpg import DDPGAgent, DDPGHyperParams, polyak_update
from agent_worker.group import GradientAverage, LoneGroup
from hp_common.normalizer import RunningNormalizer


def test_normalizer_matches_numpy_over_several_updates():
    rng = np.random.default_rng(0)
    data = rng.normal([1.0, -3.0, 0.0], [2.0, 0.5, 1e-4], size=(3000, 3))
    norm = RunningNormalizer(3, eps=0.01, clip_range=5.0)
    for chunk in np.array_split(data, 7):
        norm.update(chunk)
    np.testing.assert_allclose(norm.mean, data.mean(0), rtol=1e-5, atol=1e-6)
    # std floors at eps for the (nearly) constant third dimension
    np.testing.assert_allclose(norm.std[:2], data.std(0)[:2], rtol=1e-4)
    assert norm.std[2] == pytest.approx(0.01)
    z = norm.normalize(np.array([[1.0 + 2.0 * 100, -3.0, 0.0]]))
    assert z[0, 0] == 5.0  # clipped to +-5


def test_normalizer_state_round_trip():
    a = RunningNormalizer(2)
    a.update(np.array([[1.0, 2.0], [3.0, 5.0]]))
    b = RunningNormalizer(2)
    b.load_state_dict(a.state_dict())
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.std, b.std)
    assert b.count == 2


def test_polyak_update_is_the_weighted_average():
    src, tgt = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    before = [p.detach().clone() for p in tgt.parameters()]
    polyak_update(tgt, src, 0.95)
    for b, s, t in zip(before, src.parameters(), tgt.parameters()):
        torch.testing.assert_close(t, 0.95 * b + 0.05 * s.detach())


def make_batch(rng, n=256, reward=-1.0):
    return {
        "obs": rng.standard_normal((n, 5)).astype(np.float32),
        "next_obs": rng.standard_normal((n, 5)).astype(np.float32),
        "goals": rng.standard_normal((n, 3)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        "rewards": np.full(n, reward, np.float32),
    }


def test_critic_regresses_onto_clipped_target():
    torch.manual_seed(0)
    agent = DDPGAgent(5, 3, 2, max_u=1.0, hp=DDPGHyperParams(hidden=32, layers=2, gamma=0.98))
    rng = np.random.default_rng(0)
    batch = make_batch(rng, reward=0.0)
    # Push the target critic's output far above 0: the clipped target must still be 0,
    # so the critic learns Q ~ 0 and never a positive return.
    with torch.no_grad():
        agent.critic_target.net[-1].bias.fill_(100.0)
    for _ in range(300):
        agent.update(batch)
    x = agent.preprocess(batch["obs"], batch["goals"])
    q = agent.critic(x, torch.as_tensor(batch["actions"])).detach()
    assert q.abs().max() < 0.5


def test_a_terminal_step_is_valued_at_its_reward_alone_and_no_dones_is_bit_identical_to_no_terminal():
    """dones = 1: the target is the reward, whatever the target critic says after it; dones = 0 everywhere
    gives exactly the update of a batch without dones (Fetch, Hand and the mazes never terminate)."""
    rng = np.random.default_rng(0)
    batch = make_batch(rng, reward=1.0)
    agents = {}
    for name, dones in (("plain", None), ("zeros", 0.0), ("terminal", 1.0)):
        torch.manual_seed(0)
        agent = DDPGAgent(
            5, 3, 2, max_u=1.0, hp=DDPGHyperParams(hidden=32, layers=2, gamma=0.9), reward_range=(0.0, 1.0)
        )
        with torch.no_grad():
            agent.critic_target.net[-1].bias.fill_(5.0)  # Q' ~ 5: a bootstrapped target would be ~ 1 + 4.5
        b = batch if dones is None else {**batch, "dones": np.full(len(batch["rewards"]), dones, np.float32)}
        losses = [agent.update(b)["critic_loss"] for _ in range(200)]
        agents[name] = (agent, losses)
    assert agents["zeros"][1] == agents["plain"][1]  # bit for bit
    for p, q in zip(agents["zeros"][0].critic.parameters(), agents["plain"][0].critic.parameters()):
        assert torch.equal(p, q)
    x = agents["terminal"][0].preprocess(batch["obs"], batch["goals"])
    with torch.no_grad():
        q_terminal = agents["terminal"][0].critic(x, torch.as_tensor(batch["actions"]))
        q_plain = agents["plain"][0].critic(x, torch.as_tensor(batch["actions"]))
    assert abs(float(q_terminal.mean()) - 1.0) < 0.1  # the reward alone
    assert float(q_plain.mean()) > 4.0  # the same transitions bootstrapped from Q' ~ 5


def test_actions_respect_bounds_with_and_without_noise():
    agent = DDPGAgent(5, 3, 2, max_u=0.5, hp=DDPGHyperParams(hidden=16, layers=1, gamma=0.98))
    rng = np.random.default_rng(1)
    obs, goals = rng.standard_normal((500, 5)) * 10, rng.standard_normal((500, 3))
    for noise, rand in ((0.0, 0.0), (0.2, 0.3), (5.0, 1.0)):
        u = agent.act(obs, goals, rng, noise, rand)
        assert u.shape == (500, 2) and np.abs(u).max() <= 0.5
    np.testing.assert_array_equal(agent.act(obs, goals, rng), agent.act(obs, goals, rng))  # test policy


def test_update_changes_actor_and_critic_but_not_targets():
    agent = DDPGAgent(5, 3, 2, max_u=1.0, hp=DDPGHyperParams(hidden=16, layers=2, gamma=0.98))
    tgt = [p.clone() for p in agent.critic_target.parameters()]
    actor = [p.clone() for p in agent.actor.parameters()]
    critic = [p.clone() for p in agent.critic.parameters()]
    m = agent.update(make_batch(np.random.default_rng(2)))
    assert set(m) == {"critic_loss", "actor_loss", "q_mean"}
    assert all(torch.equal(a, b) for a, b in zip(tgt, agent.critic_target.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(actor, agent.actor.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(critic, agent.critic.parameters()))
    assert all(p.requires_grad for p in agent.critic.parameters())


def test_flushing_denormals_changes_no_update():
    """Late in a run Adam's moments of dead units decay into the denormal range (46 % of them in a
    FetchPush checkpoint), which makes every update ~45 % slower on x86; workers flush them to zero
    by default. The same updates from a state full of denormals, flushed and not, must agree."""
    torch.manual_seed(0)
    hp = DDPGHyperParams(hidden=32, layers=2, gamma=0.98)
    rng = np.random.default_rng(3)
    batches = [make_batch(rng, reward=-float(i % 2)) for i in range(8)]
    base = DDPGAgent(5, 3, 2, max_u=1.0, hp=hp)
    for b in batches[:3]:
        base.update(b)
    with torch.no_grad():  # every other moment entry becomes a denormal, as in a long run's dead units
        for opt in (base.actor_opt, base.critic_opt):
            for s in opt.state.values():
                for k in ("exp_avg", "exp_avg_sq"):
                    s[k].view(-1)[::2] = 1e-39
    runs = {}
    try:
        for flush in (False, True):
            agent = DDPGAgent(5, 3, 2, max_u=1.0, hp=hp)
            agent.load_state(copy.deepcopy(base.training_state()))  # load_state_dict keeps the tensors it is given
            torch.set_flush_denormal(flush)
            moment = agent.critic_opt.state[next(iter(agent.critic_opt.state))]["exp_avg_sq"]
            assert (moment.view(-1)[:1] * 1.0).item() == (0.0 if flush else pytest.approx(1e-39, rel=1e-2))
            losses = [agent.update(b) for b in batches[3:]]
            runs[flush] = (
                losses,
                [p.detach().clone() for p in (*agent.actor.parameters(), *agent.critic.parameters())],
            )
    finally:
        torch.set_flush_denormal(False)
    (losses_off, weights_off), (losses_on, weights_on) = runs[False], runs[True]
    for a, b in zip(losses_off, losses_on):
        assert a == pytest.approx(b, rel=1e-6, abs=1e-9)
    for a, b in zip(weights_off, weights_on):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("target_every, per_cycle", [(0, 1), (1, 6), (2, 3), (4, 2), (6, 1)])
def test_target_networks_update_on_the_schedule_asked(target_every, per_cycle):
    """0 is the reference's once per cycle (after the last update); n > 0 is after every n-th update, and
    after the cycle's last one when n does not divide the updates, so no cycle ends with stale targets."""
    from agent_worker.config import WorkerConfig
    from agent_worker.loop import Worker

    w = Worker(
        WorkerConfig(
            env="FetchReach-v4",
            cycles=2,
            updates=6,
            target_every=target_every,
            batch_size=16,
            test_episodes=1,
            ddpg=DDPGHyperParams(hidden=16),
            buffer_size=2_000,
            progress=False,
            tensorboard=False,
        )
    )
    calls = []
    real = w.agent.update_targets
    real_many = w.agent.update_many
    w.agent.update_many = lambda batches: [calls.append("u") or m for m in real_many(batches)]
    w.agent.update_targets = lambda: (calls.append("t"), real())[1]
    w.train_epoch()
    cycle = calls[: len(calls) // 2]
    assert calls == cycle * 2 and cycle.count("u") == 6 and cycle.count("t") == per_cycle
    assert cycle.index("t") == (target_every or 6)  # the first one comes after the n-th update
    assert cycle[-1] == "t"  # and a cycle's last update is always followed by one


class CountingGroup(LoneGroup):
    """A group of one that counts the gradient all-reduces and the tensors in each."""

    def __init__(self) -> None:
        self.reduces: list[int] = []

    def start_average(self, params) -> GradientAverage:
        self.reduces.append(sum(1 for p in params if p.grad is not None))
        return GradientAverage()


def test_pipelined_updates_are_the_sequential_updates_bit_for_bit_in_half_the_all_reduces():
    hp = DDPGHyperParams(hidden=32, layers=2, gamma=0.98)
    rng = np.random.default_rng(5)
    batches = [make_batch(rng, reward=-float(i % 3 == 0)) for i in range(7)]
    torch.manual_seed(1)
    sequential = DDPGAgent(5, 3, 2, max_u=1.0, hp=hp, group=CountingGroup())
    pipelined = DDPGAgent(5, 3, 2, max_u=1.0, hp=hp, group=CountingGroup())
    pipelined.load_state(copy.deepcopy(sequential.training_state()))
    for agent in (sequential, pipelined):  # the same normalisers, so that the batches mean the same inputs
        agent.update_normalizers(
            np.concatenate([b["obs"] for b in batches]), np.concatenate([b["goals"] for b in batches])
        )
    one_by_one = [sequential.update(b) for b in batches]
    many = pipelined.update_many(iter(batches[:4])) + pipelined.update_many(batches[4:])
    assert many == one_by_one and len(many) == 7
    for name, a in sequential.training_state().items():
        for key, value in tensors(a):
            other = dict(tensors(pipelined.training_state()[name]))[key]
            assert torch.equal(value, other), (name, key)
    # Sequential: critic, actor, critic, actor, ...; pipelined: critic, then (actor + next critic), ..., actor.
    n_actor, n_critic = len(list(sequential.actor.parameters())), len(list(sequential.critic.parameters()))
    assert sequential.group.reduces == [n_critic, n_actor] * 7
    both = n_actor + n_critic
    assert pipelined.group.reduces == [n_critic, both, both, both, n_actor] + [n_critic, both, both, n_actor]
    assert pipelined.update_many([]) == []


def tensors(state, prefix=""):
    """(name, tensor) pairs of a nested state dict (optimiser states included)."""
    if isinstance(state, torch.Tensor):
        yield prefix, state
    elif isinstance(state, dict):
        for k, v in state.items():
            yield from tensors(v, f"{prefix}.{k}")
    elif isinstance(state, (list, tuple)):
        for i, v in enumerate(state):
            yield from tensors(v, f"{prefix}.{i}")
