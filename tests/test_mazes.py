"""The mazes' 0/1 path: reward range, success key, success radius and gamma read from the env; our maze
ids' episode semantics; a TD target that keeps the maze's positive reward (pure, no Zenoh); and a short
PointMaze U learning run through hp-run with the planner on."""

import tempfile

import numpy as np
import pytest
import torch

from agent_worker.ddpg import DDPGAgent, DDPGHyperParams, td_target_range
from agent_worker.envs import EnvSpecError, env_info, episode_success, make_env, probe_rewards, probe_success_radius
from agent_worker.mazes import ANT_TORSO_QUATERNION, G_MAP, GYMNASIUM_ANT_GEAR, MAZES, U_MAP, upside_down

FETCH = ["FetchReach-v4", "FetchPush-v4"]


@pytest.mark.parametrize("env_id", FETCH)
def test_fetch_geometry_is_what_it_always_was(env_id):
    """The Fetch path is unchanged: -1/0 rewards, radius 0.05, gamma exactly the 0.98 of before, and a TD
    range bit-equal to the old clamp(-1/(1-gamma), 0)."""
    info = env_info(make_env(env_id, seed=0))
    assert (info.reward_failure, info.reward_success) == (-1.0, 0.0)
    assert info.distance_threshold == 0.05
    assert info.default_gamma == 0.98
    lo, hi = td_target_range(info.reward_range, info.default_gamma)
    assert lo == -(1.0 / (1.0 - 0.98)) and hi == 0.0 and str(hi) == "0.0"  # not -0.0


@pytest.mark.parametrize("env_id", list(MAZES))
def test_maze_geometry_is_read_from_the_env(env_id):
    info = env_info(make_env(env_id, seed=0))
    assert (info.reward_failure, info.reward_success) == (0.0, 1.0)
    assert info.distance_threshold == 0.45  # hard-coded in gymnasium-robotics' compute_reward, found by probing
    assert info.goal_dim == 2
    assert info.default_gamma == 1.0 - 1.0 / info.max_episode_steps
    assert td_target_range(info.reward_range, info.default_gamma) == (0.0, 1.0 / (1.0 - info.default_gamma))


@pytest.mark.parametrize(
    "env_id, target_every",
    [
        ("FetchReach-v4", 0),
        ("HandManipulateBlockRotateZ-v1", 0),
        ("PointMazeU-v3", 1),
        ("AntMazeU-v5", 1),
        ("AntMaze_UMaze-v5", 1),
    ],
)
def test_target_networks_follow_every_update_on_the_mazes_only(env_id, target_every):
    """The reference's once-per-cycle target update stays the default for Fetch and Hand; the mazes update
    their targets after every update (their values must travel back over 300-1,500 steps; docs/results.md, Mazes)."""
    from agent_worker.config import WorkerConfig
    from agent_worker.loop import Worker

    w = Worker(
        WorkerConfig(
            env=env_id, rollouts=1, buffer_size=1_000, ddpg=DDPGHyperParams(hidden=8), progress=False, tensorboard=False
        )
    )
    assert w.target_every == target_every and w.group_settings()["target_every"] == target_every
    assert (
        Worker(
            WorkerConfig(
                env=env_id,
                rollouts=1,
                buffer_size=1_000,
                target_every=3,
                progress=False,
                tensorboard=False,
                ddpg=DDPGHyperParams(hidden=8),
            )
        ).target_every
        == 3
    )


def test_td_target_range_covers_every_horizon():
    gamma = 0.9
    for rewards in ((-1.0, 0.0), (0.0, 1.0), (-2.0, 3.0), (0.5, 1.0)):
        lo, hi = td_target_range(rewards, gamma)
        for horizon in (1, 5, 200):
            for r in rewards:
                ret = r * (1 - gamma**horizon) / (1 - gamma)  # a constant reward for `horizon` steps
                assert lo <= ret <= hi


def test_success_is_read_from_either_key():
    assert episode_success({"is_success": 1.0}) == 1.0  # Fetch, Hand
    assert episode_success({"success": True}) == 1.0  # the mazes
    assert episode_success({"success": False, "x_position": 3.0}) == 0.0
    assert episode_success({}) == 0.0


def test_probes_find_rewards_and_radius_of_any_distance_reward():
    def reward(achieved, desired, info):  # reward 5 within 0.3, else 2
        return np.where(np.linalg.norm(achieved - desired, axis=-1) <= 0.3, 5.0, 2.0)

    goal = np.array([1.0, -2.0, 0.5])
    assert probe_rewards(reward, goal) == (5.0, 2.0)
    assert probe_success_radius(reward, goal, 5.0) == 0.3

    with pytest.raises(ValueError, match="not a sparse goal reward"):
        probe_rewards(lambda a, d, i: np.zeros(len(a)), goal)


def test_critic_keeps_the_positive_reward_of_a_zero_one_task():
    """With 0/1 rewards, the old [-1/(1-gamma), 0] clip turned every target into 0; the range from the env's
    rewards lets the critic learn the value of a rewarded transition."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    n = 64
    batch = {
        "obs": rng.standard_normal((n, 5)).astype(np.float32),
        "goals": rng.standard_normal((n, 3)).astype(np.float32),
        "next_obs": rng.standard_normal((n, 5)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        "rewards": np.ones(n, np.float32),
    }
    hp = DDPGHyperParams(hidden=32, layers=2, gamma=0.5)  # targets 1 + 0.5 Q' -> Q = 2 at the fixed point
    q_learnt = {}
    for name, rewards in (("maze", (0.0, 1.0)), ("fetch", (-1.0, 0.0))):
        torch.manual_seed(0)
        agent = DDPGAgent(5, 3, 2, max_u=1.0, hp=hp, reward_range=rewards)
        for i in range(400):
            agent.update(batch)
            if i % 20 == 19:
                agent.update_targets()
        x = agent.preprocess(batch["obs"], batch["goals"])
        with torch.no_grad():
            q_learnt[name] = float(agent.critic(x, torch.as_tensor(batch["actions"])).mean())
    assert q_learnt["maze"] > 0.8  # targets of 1 + gamma Q' >= ~1: the reward is learnt (1.17 measured)
    assert abs(q_learnt["fetch"]) < 0.2  # the same transitions under Fetch's clip: erased to 0


def _cell_of(env, xy):
    maze = env.unwrapped.maze
    col = int(np.floor((xy[0] + maze.x_map_center) / maze.maze_size_scaling))
    row = int(np.floor((maze.y_map_center - xy[1]) / maze.maze_size_scaling))
    return row, col


@pytest.mark.parametrize("env_id", list(MAZES))
def test_an_episode_is_one_attempt_at_one_goal_from_a_fixed_cell(env_id):
    env = make_env(env_id, seed=0)
    maze_map = U_MAP if "U-" in env_id else G_MAP
    reset_cell = next((r, c) for r, row in enumerate(maze_map) for c, v in enumerate(row) if v == "r")
    goal_cells = set()
    for _ in range(40):
        obs, _ = env.reset()
        assert _cell_of(env, obs["achieved_goal"]) == reset_cell  # the start: one cell, with gymnasium's noise
        goal_cell = _cell_of(env, obs["desired_goal"])
        assert maze_map[goal_cell[0]][goal_cell[1]] == 0  # a free cell other than the start
        goal_cells.add(goal_cell)
    free = sum(v == 0 for row in maze_map for v in row)
    assert len(goal_cells) >= free - 1  # goals come from (nearly) every free cell in 40 draws

    obs, _ = env.reset()
    goal = obs["desired_goal"].copy()
    steps = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        steps += 1
        assert reward in (0.0, 1.0) and "success" in info
        np.testing.assert_array_equal(obs["desired_goal"], goal)  # the goal never moves within the episode
        if terminated or truncated:
            break
    assert not terminated and steps == env.spec.max_episode_steps  # never ends early: judged at the last step
    env.close()


@pytest.mark.parametrize("env_id", ["AntMazeU-v5", "AntMaze_UMaze-v5", "PointMazeU-v3"])
def test_every_maze_observation_holds_the_agents_position(env_id):
    """The policy sees (observation, desired goal), so its observation must say where the agent is: PointMaze's
    does (x, y first); gymnasium's AntMaze reports x, y only as the achieved goal, and the worker appends them.
    The ant's torso height and quaternion keep their places; a step away, the observation follows the ant."""
    env = make_env(env_id, seed=0)
    obs, _ = env.reset()
    where = slice(0, 2) if env_id.startswith("Point") else slice(-2, None)
    assert env.observation_space["observation"].shape == obs["observation"].shape
    assert env.observation_space.contains(obs)
    for _ in range(30):
        np.testing.assert_array_equal(obs["observation"][where], obs["achieved_goal"])
        obs, *_ = env.step(env.action_space.sample())
    if env_id.startswith("Ant"):
        assert obs["observation"].shape == (env.unwrapped.observation_space["observation"].shape[0] + 2,)
        assert np.linalg.norm(obs["observation"][ANT_TORSO_QUATERNION]) == pytest.approx(1.0)
        assert 0.2 < obs["observation"][0] < 1.5  # the torso's height, where it was
    env.close()


def test_an_ant_is_upside_down_once_its_own_z_axis_points_below_the_horizon():
    def about(axis: int, degrees: float) -> np.ndarray:
        q = np.zeros(4)
        q[0], q[axis] = np.cos(np.radians(degrees) / 2), np.sin(np.radians(degrees) / 2)
        return q

    upright, on_its_back = np.array([1.0, 0, 0, 0]), about(1, 180)
    assert not upside_down(upright) and upside_down(on_its_back) and upside_down(-on_its_back)  # q and -q alike
    assert [bool(upside_down(about(2, d))) for d in (80, 100)] == [False, True]  # tipped past 90 degrees about y
    assert not upside_down(about(3, 180))  # turned about the vertical, still on its feet


def test_end_on_flip_ends_an_ant_maze_episode_as_a_terminal_state_when_the_ant_lies_on_its_back():
    """Uniformly random actions flip the ant within a few hundred steps (bench/ant_flips.py: 10 of 10 episodes,
    the first flip at a median step of 142). With end_on_flip the episode ends there, terminated, with the ant
    on its back; without it, the same actions run the whole 700 steps."""
    lengths = {}
    for end_on_flip in (False, True):
        env = make_env("AntMazeU-v5", seed=0, end_on_flip=end_on_flip)
        rng = np.random.default_rng(0)
        env.reset(seed=0)
        for step in range(1, env.spec.max_episode_steps + 1):  # noqa: B007 (read after the loop)
            obs, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, 8))
            if terminated or truncated:
                break
        lengths[end_on_flip] = step
        flipped = bool(upside_down(obs["observation"][ANT_TORSO_QUATERNION]))
        if end_on_flip:
            assert terminated and not truncated and flipped and info["flipped"]
        else:
            assert truncated and not terminated
        env.close()
    assert lengths[True] < lengths[False] == 700
    with pytest.raises(EnvSpecError, match="ant mazes"):
        make_env("PointMazeU-v3", end_on_flip=True)


def test_a_worker_with_end_on_flip_stores_its_flipped_episodes_as_terminal():
    """Through the worker's own envs and rollout: random actions flip the ant, the episode stops there and is
    stored terminal, so replay marks its last step done; without the option nothing is terminal."""
    from agent_worker.config import WorkerConfig
    from agent_worker.loop import Worker
    from agent_worker.rollout import run_episodes
    from hp_common.goal_geometry import GoalGeometry

    for end_on_flip in (True, False):
        w = Worker(
            WorkerConfig(
                env="AntMazeU-v5",
                end_on_flip=end_on_flip,
                cycles=1,
                updates=1,
                batch_size=16,
                test_episodes=1,
                ddpg=DDPGHyperParams(hidden=16),
                progress=False,
                tensorboard=False,
            )
        )
        batch = run_episodes(w.envs, w.agent, w.rng, random_eps=1.0, subgoal_geometry=GoalGeometry(2, 0.45))
        assert [e.terminal for e in batch.episodes] == [end_on_flip] * 2
        assert all((len(e) < 700) == end_on_flip for e in batch.episodes)
        w.buffer.add(batch.episodes[0])
        assert ("dones" in w.buffer.sample(8)) == end_on_flip


def test_a_gentler_ant_gear_keeps_the_ant_upright_under_the_random_actions_that_flip_it_at_gymnasiums_150():
    """The same 700 uniformly random actions: at gymnasium's gear of 150 they put the ant on its back, at 60 they
    leave it on its feet (bench/ant_flips.py --exploration 1.0 0.2: 10 of 10 episodes flipped at 150, 1 of 10 at
    60). The worker builds its training and test envs with the gear it is given; any other env refuses it."""
    from agent_worker.config import WorkerConfig
    from agent_worker.loop import Worker

    ended_on_its_back = {}
    for gear in (None, 60.0):
        env = make_env("AntMazeU-v5", seed=0, ant_gear=gear)
        assert np.all(env.unwrapped.ant_env.model.actuator_gear[:, 0] == (gear or GYMNASIUM_ANT_GEAR))
        rng = np.random.default_rng(0)
        env.reset(seed=0)
        for _ in range(env.spec.max_episode_steps):
            obs, *_ = env.step(rng.uniform(-1, 1, 8))
        ended_on_its_back[gear] = bool(upside_down(obs["observation"][ANT_TORSO_QUATERNION]))
        env.close()
    assert ended_on_its_back == {None: True, 60.0: False}

    w = Worker(
        WorkerConfig(
            env="AntMazeU-v5",
            ant_gear=30.0,
            cycles=1,
            updates=1,
            batch_size=16,
            test_episodes=1,
            ddpg=DDPGHyperParams(hidden=16),
            progress=False,
            tensorboard=False,
        )
    )
    assert {float(g) for e in w.envs + w.test_envs for g in e.unwrapped.ant_env.model.actuator_gear[:, 0]} == {30.0}
    for env_id, gear in (("PointMazeU-v3", 60.0), ("AntMazeU-v5", 0.0), ("AntMazeU-v5", float("nan"))):
        with pytest.raises(EnvSpecError, match="ant mazes"):
            make_env(env_id, ant_gear=gear)


@pytest.mark.parametrize("env_id", ["PointMazeU-v3", "AntMazeG-v5"])
def test_making_a_maze_leaves_no_model_file_behind(env_id, tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where gymnasium-robotics writes its model file
    (tmp_path / "ant_maze-not-a-model.txt").write_text("someone else's")
    envs = [make_env(env_id, seed=s) for s in range(3)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ant_maze-not-a-model.txt"]
    for env in envs:  # the model was loaded before its file went: the envs still run
        env.reset()
        _, reward, *_ = env.step(env.action_space.sample())
        assert reward in (0.0, 1.0)
        env.close()


@pytest.mark.learning
@pytest.mark.timeout(900)
def test_point_maze_u_learns_through_hp_run_with_plans_on_the_zero_one_path(tmp_path):
    """PointMazeU-v3 through hp-run with the planner on, 140 episodes (7 epochs of 10 cycles, 10 test episodes
    each): the worker declares the maze's radius, the planner qualifies at 2 x 0.45 and plans, the plans (2-D)
    are followed, the critic's values are those of a 0/1 task (> 0; the old [-1/(1-gamma), 0] clip held them
    at <= 0), and the policy learns: an epoch with plans reaches >= 0.3 test success. Plans come when the
    planner has trained 1,000 steps, so in the worker's epoch 3 or 4 depending on the machine: on the 2-core
    AMD VM of 2026-12-17, epoch 4, and with 5 epochs the test rested on that one epoch's 10 episodes (0.1-0.5
    in the 5 runs whose figures were kept, 2 of them under 0.3). With 7, seed 0 there: best planned epoch 0.7
    and 0.9 (two runs); seeds 1 and 2 with 6 epochs: 0.9 and 0.7 (docs/results.md, Mazes)."""
    import subprocess
    import sys

    from agent_worker.metrics import read_metrics

    proc = subprocess.run(
        # The settings its floor was measured with (time-sample), not the preset's route-sample.
        [
            sys.executable,
            "-m",
            "launcher",
            "--env",
            "PointMazeU-v3",
            "--workers",
            "1",
            "--planner",
            "on",
            "--epochs",
            "7",
            "--cycles",
            "10",
            "--warmup-episodes",
            "20",
            "--strategy",
            "time",
            "--port",
            "0",
            "--run-dir",
            str(tmp_path),
            "--worker-args=--test-episodes 10 --no-tensorboard",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=840,
    )
    assert proc.returncode == 0, proc.stdout[-3000:]
    planner_log = (tmp_path / "planner" / "planner.log").read_text()
    assert "new task PointMazeU-v3: goal size 2, k 4, distance threshold 0.45, from the known-env table" in planner_log
    rows = read_metrics(tmp_path / "worker-0" / "metrics.jsonl")
    assert [r["episodes"] for r in rows] == [20, 40, 60, 80, 100, 120, 140]
    planned = [r for r in rows if r["plan_share"] > 0]
    assert planned and rows[-1]["planner_version"] > 0  # plans arrived and were followed
    assert all(r["q_mean"] > 1.0 for r in rows)  # measured 5.2-6.9 after the first epoch, 79-96 after the last
    assert max(r["test_success"] for r in planned) >= 0.3, [(r["test_success"], r["plan_share"]) for r in rows]


def test_a_miss_is_looked_for_among_other_goals_when_far_away_is_no_miss():
    def reward(achieved, desired, info):  # only the sign pattern counts, as a broken quaternion would
        return np.where(np.all(np.sign(achieved) == np.sign(desired), axis=-1), 0.0, -1.0)

    goal = np.array([0.5, 0.5])
    draws = iter([np.array([0.2, 0.1]), np.array([-0.3, 0.4])])
    assert probe_rewards(reward, goal, lambda: next(draws)) == (0.0, -1.0)
    with pytest.raises(ValueError, match="not a sparse goal reward"):
        probe_rewards(reward, goal)
