"""The planner without Zenoh: learning an L-shaped corridor, inference copy, checkpoints, options."""

import numpy as np
import pytest
import torch

from planner_service import checkpoint as ckpt
from planner_service.model import NumpyPlanner, Seq2SeqPlanner
from planner_service.planner import PlannerSettings, TaskPlanner

# L-shaped corridor: leg A along y = 0.1 (x in [0, 0.9]), leg B along x = 0.9 (y in [0.1, 1.0]); width 0.2.
CORNER = np.array([0.9, 0.1])


def in_corridor(p, margin=0.05):
    x, y = p
    leg_a = -margin <= x <= 1.0 + margin and 0.0 - margin <= y <= 0.2 + margin
    leg_b = 0.8 - margin <= x <= 1.0 + margin and -margin <= y <= 1.0 + margin
    return leg_a or leg_b


def corridor_episode(rng, T=50):
    start = np.array([rng.uniform(0.0, 0.4), 0.1 + rng.uniform(-0.05, 0.05)])
    goal = np.array([0.9 + rng.uniform(-0.05, 0.05), rng.uniform(0.6, 1.0)])
    corner = CORNER + rng.uniform(-0.03, 0.03, 2)
    l1, l2 = np.linalg.norm(corner - start), np.linalg.norm(goal - corner)
    s = np.linspace(0, l1 + l2, T + 1)
    pts = np.where(
        s[:, None] <= l1,
        start + (corner - start) * (s[:, None] / l1),
        corner + (goal - corner) * ((s[:, None] - l1) / l2),
    )
    return (pts + rng.normal(0, 0.005, pts.shape)).astype(np.float32)


def small_settings(**kw):
    base = dict(
        goal_dim=2,
        k=3,
        buffer_episodes=2000,
        batch_size=64,
        lr=3e-3,
        warmup_episodes=50,
        updates_per_episode=2,
        publish_every=10,
        seed=0,
        distance_threshold=0.05,
        min_train_steps=1,
    )
    base.update(kw)
    return PlannerSettings(**base)


def train(p: TaskPlanner, n_eps=300, steps=300, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n_eps):
        assert p.ingest(corridor_episode(rng))
    for _ in range(steps):
        p.train_step()
    p.publish()


@pytest.mark.timeout(180)
@pytest.mark.parametrize("strategy,reverse", [("time", False), ("route", True)])
def test_l_corridor_subgoals_follow_the_corridor(strategy, reverse):
    p = TaskPlanner(small_settings(strategy=strategy, reverse_decoding=reverse))
    train(p)
    start, goal = np.array([0.1, 0.1], np.float32), np.array([0.9, 0.9], np.float32)
    out = p.plan(start, goal)
    assert out is not None
    sg, version = out
    assert sg.shape == (3, 2) and version == p.train_steps
    for q in sg:
        assert in_corridor(q), f"subgoal {q} outside the corridor: {sg}"
    # the middle subgoal is near the corner, far from the straight line through the wall
    assert np.linalg.norm(sg[1] - CORNER) < 0.15, sg
    mid = (start + goal) / 2
    assert np.linalg.norm(sg[1] - mid) > 0.35
    # ordered from start to goal along the path
    assert sg[0][0] < sg[1][0] + 0.05 and sg[2][1] > sg[1][1]


def test_numpy_inference_matches_torch():
    torch.manual_seed(1)
    net = Seq2SeqPlanner(7, 64)
    s, g = torch.randn(4, 7), torch.randn(4, 7)
    with torch.no_grad():
        ref = net(s, g, 5).numpy()
    np.testing.assert_allclose(NumpyPlanner(net)(s.numpy(), g.numpy(), 5), ref, atol=1e-5)


def test_not_ready_until_warmup_and_training():
    p = TaskPlanner(small_settings(warmup_episodes=10, min_train_steps=20))
    rng = np.random.default_rng(0)
    assert p.plan(np.zeros(2), np.ones(2)) is None
    for _ in range(9):
        p.ingest(corridor_episode(rng))
    for _ in range(20):
        p.train_step()
    assert not p.ready and p.plan(np.zeros(2), np.ones(2)) is None  # 20 steps, 9 of 10 warm-up episodes
    p.ingest(corridor_episode(rng))
    assert p.ready and p.plan(np.zeros(2), np.ones(2)) is not None
    q = TaskPlanner(small_settings(warmup_episodes=1, min_train_steps=20))
    q.ingest(corridor_episode(rng))
    for _ in range(19):
        q.train_step()
    q.publish()
    assert not q.ready  # the warm-up is reached, but one step short of the training it needs
    q.train_step()
    q.publish()
    assert q.ready


def test_unqualified_episodes_stay_out_of_the_buffer():
    p = TaskPlanner(small_settings())
    still = np.zeros((51, 2), np.float32)
    still[:, 0] = np.linspace(0, 0.05, 51)  # moved only 1 x delta
    assert not p.ingest(still)
    assert p.filled == 0 and p.budget == 0 and p.counters["unqualified"] == 1
    assert p.train_step() is None  # nothing to sample


def test_only_filled_rows_are_sampled_and_budget_is_capped():
    p = TaskPlanner(small_settings(buffer_episodes=100, max_backlog=5, updates_per_episode=2))
    rng = np.random.default_rng(0)
    for _ in range(3):
        p.ingest(corridor_episode(rng))
    assert p.budget == 5  # capped backlog
    rows_n, _ = p._batch()
    assert rows_n.shape == (64, 5, 2)
    filled_n = p.norm.normalize(p.labels[:3])
    # every sampled row is one of the three filled ones (never an all-zero empty row)
    for r in rows_n:
        assert min(np.abs(r - f).max() for f in filled_n) < 1e-6
    assert p.take_budget(100) == 5 and p.take_budget(100) == 0


def test_ring_buffer_wraps():
    p = TaskPlanner(small_settings(buffer_episodes=4))
    rng = np.random.default_rng(0)
    for _ in range(6):
        p.ingest(corridor_episode(rng))
    assert p.filled == 4 and p.ptr == 2


def test_quaternion_part_is_renormalised():
    p = TaskPlanner(
        PlannerSettings(goal_dim=7, k=2, warmup_episodes=1, min_train_steps=1, buffer_episodes=10, batch_size=8)
    )
    rng = np.random.default_rng(0)
    ag = np.zeros((11, 7), np.float32)
    ag[:, 0] = np.linspace(0, 0.5, 11)
    ag[:, 3:] = rng.normal(size=(11, 4))
    assert p.ingest(ag)
    p.train_step()
    sg, _ = p.plan(ag[0], ag[-1])
    np.testing.assert_allclose(np.linalg.norm(sg[:, 3:], axis=1), 1.0, atol=1e-5)


def test_rho_weighting_weights_each_episodes_likelihood_by_its_rho():
    """Eq. 6: each sample's NLL is scaled by its episode's rho (normalised to batch mean 1). Episodes of
    very different rho (straight T = 20, dawdling T = 200 over the same corridor) make the weighted loss
    differ from the plain one; the step must return the weighted one, and then train on it."""
    p = TaskPlanner(small_settings(rho_weighting=True))
    rng = np.random.default_rng(0)
    for i in range(40):
        p.ingest(corridor_episode(rng, T=20 if i % 2 else 200))
    assert p.rhos[: p.filled].max() > 5 * p.rhos[: p.filled].min()
    state = p.rng.bit_generator.state
    rows_n, rho = p._batch()
    p.rng.bit_generator.state = state  # train_step draws this same batch
    target = torch.from_numpy(rows_n[:, 2:])
    with torch.no_grad():
        mean = p.model(torch.from_numpy(rows_n[:, 0]), torch.from_numpy(rows_n[:, 1]), p.s.k, teacher=target)
        log_std = p.model.log_std.clamp(-5.0, 2.0)
        per_sample = (0.5 * ((target - mean) * torch.exp(-log_std)).pow(2) + log_std).sum(dim=(1, 2)).double()
    weight = torch.from_numpy(rho).double() / float(np.mean(rho))
    weighted, plain = float((per_sample * weight).mean()), float(per_sample.mean())
    assert abs(weighted - plain) > 0.01 * abs(plain)  # far outside the tolerance below
    assert p.train_step() == pytest.approx(weighted, rel=1e-4)
    losses = [p.train_step() for _ in range(50)]
    assert all(np.isfinite(losses)) and losses[-1] < losses[0]


def test_checkpoint_round_trip_gives_same_plans(tmp_path):
    p = TaskPlanner(small_settings())
    train(p, n_eps=100, steps=30)
    ckpt.save(tmp_path, "Corridor-v0", {"planner": p.state_dict()})
    files = list((tmp_path / "Corridor-v0").iterdir())
    assert [f.name for f in files] == ["planner.pt"]  # no temp file left behind
    st = ckpt.load(tmp_path / "Corridor-v0" / "planner.pt")["planner"]
    q = TaskPlanner(small_settings(seed=123))
    q.load_state_dict(st)
    assert q.filled == p.filled and q.train_steps == p.train_steps
    a, b = p.plan(np.zeros(2), np.ones(2)), q.plan(np.zeros(2), np.ones(2))
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1]
    # training continues exactly where it stopped: with the same minibatches, the restored Adam moments
    # give the same loss and the same weights (a fresh optimiser would step differently)
    q.rng.bit_generator.state = p.rng.bit_generator.state
    for _ in range(3):
        assert q.train_step() == p.train_step()
    for name, tensor in p.model.state_dict().items():
        assert torch.equal(tensor, q.model.state_dict()[name]), name
    with pytest.raises(ValueError):
        TaskPlanner(small_settings(goal_dim=3)).load_state_dict(st)


def test_checkpoint_loader_refuses_pickled_objects(tmp_path):
    import fractions

    path = tmp_path / "evil.pt"
    torch.save({"x": fractions.Fraction(1, 3)}, path)  # an arbitrary (non-allowlisted) Python object
    with pytest.raises(Exception, match="Weights only load failed"):  # torch's weights_only refusal, nothing else
        ckpt.load(path)


def test_training_accounts_for_owed_done_dropped_and_the_age_of_the_weights():
    """#26's honest accounting: with a backlog cap of 30 and 10 updates per episode, 5 qualified episodes owe
    50 updates, 20 of which the cap drops; training 12 of them leaves 18 pending; the served weights lag the
    trainer until published."""
    p = TaskPlanner(small_settings(updates_per_episode=10, max_backlog=30, publish_every=1000, warmup_episodes=1))
    rng = np.random.default_rng(0)
    for _ in range(5):
        assert p.ingest(corridor_episode(rng))
    acc = p.training_account()
    assert (acc["updates_owed"], acc["updates_dropped"], acc["updates_pending"], acc["updates_done"]) == (50, 20, 30, 0)
    assert acc["weights_age_s"] is None and acc["updates_per_episode_made"] == 0.0
    for _ in range(12):
        p.train_step()
        p.spend_budget(1)
    acc = p.training_account()
    assert (acc["updates_done"], acc["updates_pending"]) == (12, 18)
    assert acc["updates_owed"] == acc["updates_done"] + acc["updates_dropped"] + acc["updates_pending"]
    assert acc["updates_per_episode_made"] == pytest.approx(12 / 5)
    assert acc["weights_behind_steps"] == 11  # the first step published (publish_every 1000): 11 steps behind
    p.publish()
    acc = p.training_account()
    assert acc["weights_behind_steps"] == 0 and 0.0 <= acc["weights_age_s"] < 60
    restored = TaskPlanner(
        small_settings(updates_per_episode=10, max_backlog=30, publish_every=1000, warmup_episodes=1)
    )
    restored.load_state_dict(p.state_dict())
    assert restored.training_account()["updates_dropped"] == 20  # kept in the checkpoint
