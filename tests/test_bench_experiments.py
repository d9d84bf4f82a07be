"""bench/experiments.py's run bookkeeping and bench/planner_start.py's replay reading (no training)."""

import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from ant_flips import flip_stats  # noqa: E402
from experiments import (  # noqa: E402
    STOPPED_EARLY,
    Args,
    RunPool,
    finished,
    main,
    met_stop_rule,
    method_label,
    run_command,
    run_lock,
    runs_for,
    set_aside_unresumable_epochs,
)
from maze_reach import play, start_corridor  # noqa: E402
from planner_start import (  # noqa: E402
    episodes_in_order,
    interleave_members,
    kept_episodes_in_order,
    planner_start_episode,
    qualified_flags,
)
from push_progress import push_progress  # noqa: E402
from subgoal_stats import subgoal_reach  # noqa: E402

from agent_worker.config import StoredGoal  # noqa: E402
from launcher.hp_run import parse_args  # noqa: E402


def write_metrics(run_dir: Path, worker: int, successes: list[float]) -> None:
    f = run_dir / f"worker-{worker}" / "metrics.jsonl"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(
        "".join(
            json.dumps({"epoch": i, "episodes": 100 * (i + 1), "test_success": s, "env_steps_per_s": 100.0}) + "\n"
            for i, s in enumerate(successes)
        )
    )


def test_a_warmup_variant_gets_its_own_run_directories():
    assert method_label("her", 50) == "her"  # no planner, so the warm-up is irrelevant
    assert method_label("k0", 50) == "k0"
    assert method_label("hp-time", 500) == "hp-time"
    assert method_label("hp-time", 50) == "hp-time-w50"
    assert method_label("k3", 50) == "k3-w50"
    assert method_label("hp-time", 50, StoredGoal.SUBGOAL) == "hp-time-w50-sg"
    assert method_label("her", 50, StoredGoal.SUBGOAL) == "her"
    plan = runs_for(Args(tasks=["FetchPush-v4"], methods=["her", "hp-route"], seeds=[0], warmup_episodes=20))
    assert [r.label for r in plan] == ["her", "hp-route-w20"]
    assert plan[1].run_dir == Path("runs/experiments/FetchPush-v4/hp-route-w20/seed0")


def test_her_ebp_is_her_with_energy_prioritised_replay():
    plan = runs_for(Args(tasks=["FetchPickAndPlace-v4"], methods=["her", "her-ebp"], seeds=[1], warmup_episodes=20))
    assert [r.label for r in plan] == ["her", "her-ebp"]  # no planner: no warm-up suffix
    assert plan[1].flags == ("--planner", "off", "--worker-args=--prioritize energy")
    assert plan[1].run_dir == Path("runs/experiments/FetchPickAndPlace-v4/her-ebp/seed1")


def test_test_episodes_reach_the_workers_beside_the_methods_own_worker_flags():
    """EBP's --prioritize and --test-episodes are two --worker-args; hp-run hands the workers both."""
    [ebp, hp] = runs_for(Args(tasks=["PointMazeU-v3"], methods=["her-ebp", "hp-time"], seeds=[0], test_episodes=20))

    def worker_args(run, args):
        cmd = run_command(args, run.task, 0, list(run.flags), run.run_dir)  # [python, -m, launcher, flags...]
        return parse_args(cmd[3:]).run.worker_args.split()

    assert worker_args(ebp, Args(test_episodes=20)) == ["--prioritize", "energy", "--test-episodes", "20"]
    assert worker_args(hp, Args(test_episodes=20)) == ["--test-episodes", "20"]
    assert worker_args(hp, Args()) == []


def test_a_set_gamma_reaches_every_methods_workers_and_needs_a_folder_of_its_own(tmp_path):
    args = Args(
        tasks=["PointMazeG-v3"],
        methods=["her", "her-ebp", "hp-route"],
        seeds=[1],
        test_episodes=20,
        gamma=0.98,
        out=tmp_path / "g",
    )
    for run in runs_for(args):
        cmd = run_command(args, run.task, 1, list(run.flags), run.run_dir)
        worker_args = parse_args(cmd[3:]).run.worker_args.split()
        assert worker_args[-4:] == ["--test-episodes", "20", "--gamma", "0.98"], run.label
    with pytest.raises(SystemExit, match="folder of their own"):
        main(Args(tasks=["PointMazeG-v3"], seeds=[1], gamma=0.98, aggregate_only=True))
    with pytest.raises(SystemExit, match="default settings"):
        main(
            Args(
                tasks=["PointMazeG-v3"],
                seeds=[1],
                gamma=0.98,
                aggregate_only=True,
                out=tmp_path / "g",
                her_runs_from=tmp_path / "bench",
            )
        )


def test_a_set_ant_gear_reaches_every_methods_workers_on_the_ant_mazes_alone_in_a_folder_of_its_own(tmp_path):
    args = Args(
        tasks=["AntMazeU-v5"],
        methods=["her", "hp-route"],
        seeds=[0],
        test_episodes=20,
        gamma=0.98,
        ant_gear=60.0,
        out=tmp_path / "g",
    )
    for run in runs_for(args):
        cmd = run_command(args, run.task, 0, list(run.flags), run.run_dir)
        worker_args = parse_args(cmd[3:]).run.worker_args.split()
        assert worker_args[-6:] == ["--test-episodes", "20", "--gamma", "0.98", "--ant-gear", "60"], run.label
    with pytest.raises(SystemExit, match="experiments-gamma0.98-ant-gear60"):
        main(Args(tasks=["AntMazeU-v5"], seeds=[0], gamma=0.98, ant_gear=60.0, aggregate_only=True))
    with pytest.raises(SystemExit, match="ant mazes alone"):
        main(
            Args(
                tasks=["AntMazeU-v5", "PointMazeU-v3"],
                seeds=[0],
                ant_gear=60.0,
                aggregate_only=True,
                out=tmp_path / "g",
            )
        )


def test_the_k_ablation_reuses_the_her_and_hp_time_arms(tmp_path):
    for seed in (0, 1):  # the issue-2 benchmark has seed 0 and 1 only
        (tmp_path / "bench" / f"seed{seed}").mkdir(parents=True)
        (tmp_path / "bench" / f"seed{seed}" / "metrics.jsonl").write_text("{}\n")
    args = Args(
        tasks=["FetchPush-v4", "FetchReach-v4"],
        seeds=[0, 1, 2],
        ablation_k=True,
        warmup_episodes=50,
        her_runs_from=tmp_path / "bench",
        out=tmp_path / "out",
    )
    plan = {(r.task, r.label, r.seed): r for r in runs_for(args)}
    assert len(plan) == 2 * 6 * 3
    k0 = plan[("FetchPush-v4", "k0", 0)]
    assert k0.reused_metrics == tmp_path / "bench" / "seed0" / "metrics.jsonl" and k0.metrics_files() == [
        k0.reused_metrics
    ]
    assert plan[("FetchPush-v4", "k0", 2)].reused_metrics is None  # no benchmark run of seed 2: it runs
    reach_k0 = plan[("FetchReach-v4", "k0", 0)]
    assert reach_k0.reused_metrics is None  # only for the first task; there it is the her arm's run
    assert reach_k0.run_dir == tmp_path / "out" / "FetchReach-v4" / "her" / "seed0"
    assert "--planner" in k0.flags and "off" in k0.flags
    k4 = plan[("FetchPush-v4", "k4-w50", 1)]
    assert k4.run_dir == tmp_path / "out" / "FetchPush-v4" / "hp-time-w50" / "seed1"
    hp_time = runs_for(
        Args(tasks=["FetchPush-v4"], methods=["hp-time"], seeds=[1], warmup_episodes=50, out=tmp_path / "out")
    )[0]
    assert (hp_time.run_dir, hp_time.flags) == (k4.run_dir, k4.flags)
    assert plan[("FetchPush-v4", "k3-w50", 1)].run_dir.parent.name == "k3-w50"


def test_stop_rule_needs_every_worker_above_threshold_for_patience_epochs(tmp_path):
    write_metrics(tmp_path, 0, [0.2, 0.9, 0.95, 1.0])
    write_metrics(tmp_path, 1, [0.2, 0.9, 0.8, 1.0])
    assert met_stop_rule(tmp_path, workers=1, threshold=0.9, patience=3) == {"worker-0": {"epoch": 3, "episodes": 400}}
    assert met_stop_rule(tmp_path, workers=1, threshold=0.9, patience=4) is None
    assert met_stop_rule(tmp_path, workers=2, threshold=0.9, patience=3) is None  # worker 1 dipped to 0.8
    assert met_stop_rule(tmp_path, workers=3, threshold=0.9, patience=1) is None  # worker 2 has no metrics yet
    with open(tmp_path / "worker-1" / "metrics.jsonl", "a") as f:  # a line the worker is still writing
        f.write('{"epoch": 4, "episodes": 500, "test_succ')
    assert met_stop_rule(tmp_path, workers=1, threshold=0.9, patience=3) is not None
    assert met_stop_rule(tmp_path, workers=2, threshold=0.9, patience=3) is None


def test_a_run_stopped_early_counts_as_finished(tmp_path):
    write_metrics(tmp_path, 0, [0.9, 0.9, 0.9])
    assert not finished(tmp_path, epochs=100, workers=1)
    (tmp_path / STOPPED_EARLY).write_text("{}")
    assert finished(tmp_path, epochs=100, workers=1)


def test_planner_start_is_the_episode_of_the_warmup_th_qualified_one():
    # Episode 0 stays put, 1 moves 0.2 then comes back (qualified: the farthest point counts),
    # 2 moves 0.08 (< 2 x 0.05), 3 moves 0.3.
    ag = np.zeros((4, 3, 3))
    ag[1, 1, 0] = 0.2
    ag[2, 1:, 0] = 0.08
    ag[3, 2, 1] = 0.3
    qualified = qualified_flags(ag, np.full(4, 2), distance_threshold=0.05)
    assert qualified.tolist() == [False, True, False, True]
    assert planner_start_episode(qualified, 1) == 2
    assert planner_start_episode(qualified, 2) == 4
    assert planner_start_episode(qualified, 3) is None


def test_a_groups_episodes_reach_the_planner_member_by_member_in_lockstep():
    rank0 = np.array([True, False, False])
    rank1 = np.array([False, False, True, True])  # one episode more: a member stopped later
    assert interleave_members([rank0, rank1]).tolist() == [True, False, False, False, False, True, True]
    assert planner_start_episode(interleave_members([rank0, rank1]), 2) == 6


def test_a_wrapped_replay_is_refused_by_the_planner_start_and_read_oldest_first_by_progress():
    replay = {"achieved_goals": np.zeros((2, 3, 3)), "lengths": np.full(2, 2), "counters": np.array([1, 2, 3])}
    with pytest.raises(ValueError, match="wrapped"):
        episodes_in_order(replay)
    replay["counters"] = np.array([0, 2, 2])
    ag, lengths = episodes_in_order(replay)
    assert ag.shape == (2, 3, 3) and lengths.tolist() == [2, 2]
    assert kept_episodes_in_order(replay)[0] == 0 and kept_episodes_in_order(replay)[1].tolist() == [0, 1]
    # Wrapped: 5 played into a ring of 3 whose next row is 2, so row 2 holds the oldest kept one (episode 3).
    replay["counters"] = np.array([2, 3, 5])
    gone, rows = kept_episodes_in_order(replay)
    assert gone == 2 and rows.tolist() == [2, 0, 1]


def test_subgoal_panels_say_when_the_worker_first_used_that_model():
    from visualize_subgoals import episodes_at_train_step, panel_title

    metrics = [
        {"episodes": 100, "planner_version": -1},
        {"episodes": 200, "planner_version": 1500},
        {"episodes": 300, "planner_version": 4100},
    ]
    assert episodes_at_train_step(metrics, 1000) == 200
    assert episodes_at_train_step(metrics, 2000) == 300
    assert episodes_at_train_step(metrics, 5000) is None
    assert panel_title(2000, metrics) == "train step 2,000\n(in use by episode 300)"
    assert panel_title(2000, None) == "train step 2,000"
    # a member of a training group: the group's episodes, not its own share
    group = [{"episodes": 100, "group_episodes": 200, "planner_version": 1500}]
    assert episodes_at_train_step(group, 1000) == 200


def test_the_wall_check_finds_the_maze_cell_of_each_subgoal_as_the_env_does():
    from visualize_subgoals import in_wall

    from agent_worker.envs import make_env

    maze = make_env("PointMazeG-v3").unwrapped.maze
    rows, cols = len(maze.maze_map), len(maze.maze_map[0])
    cells = [(r, c) for r in range(rows) for c in range(cols)]
    rng = np.random.default_rng(0)
    # A point anywhere in each cell (not only at its centre), in a (rows, cols, 2) batch, as plans are (pairs, k, 2).
    points = np.stack(
        [maze.cell_rowcol_to_xy(np.array(rc)) + rng.uniform(-0.49, 0.49, 2) * maze.maze_size_scaling for rc in cells]
    ).reshape(rows, cols, 2)
    expected = np.array([[cell == 1 for cell in row] for row in maze.maze_map])
    np.testing.assert_array_equal(in_wall(points, maze), expected)
    assert [tuple(maze.cell_xy_to_rowcol(p)) for p in points.reshape(-1, 2)] == cells  # the env's own verdict
    far = maze.cell_rowcol_to_xy(np.array([0, 0])) + np.array([-5.0, 5.0])  # off the map: no corridor there
    assert in_wall(far[None], maze).tolist() == [True]


def stand_in(ready: Path) -> list[str]:
    """A stand-in for hp-run: exits 0 on SIGTERM, as hp-run does once its workers have checkpointed;
    touches `ready` once its handler is installed."""
    code = (
        "import pathlib, signal, sys, time; signal.signal(signal.SIGTERM, lambda *a: sys.exit(0)); "
        f"pathlib.Path({str(ready)!r}).touch(); time.sleep(60)"
    )
    return [sys.executable, "-c", code]


def start_in_thread(pool: RunPool, args: Args, run_dir: Path) -> tuple[threading.Thread, dict]:
    result: dict = {}
    thread = threading.Thread(
        target=lambda: result.update(rc=pool.run_until_done(args, stand_in(run_dir / "ready"), run_dir))
    )
    thread.start()
    deadline = time.monotonic() + 30
    while not (run_dir / "ready").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    return thread, result


def test_stopping_the_runner_stops_every_run_in_flight_and_starts_no_new_one(tmp_path):
    pool = RunPool(poll_s=0.05)
    thread, result = start_in_thread(pool, Args(parallel=2), tmp_path)
    pool.stop_all()
    thread.join(timeout=30)
    assert not thread.is_alive() and result["rc"] == 0
    assert not (tmp_path / STOPPED_EARLY).exists()  # stopped by the user, not by the rule: it resumes next time
    assert pool.run_until_done(Args(parallel=2), stand_in(tmp_path / "ready2"), tmp_path) is None
    assert not (tmp_path / "ready2").exists()


def test_a_run_that_meets_the_stop_rule_is_stopped_and_marked(tmp_path):
    args = Args(parallel=2, stop_at_success=0.9, stop_patience=3)
    thread, result = start_in_thread(RunPool(poll_s=0.05), args, tmp_path)
    write_metrics(tmp_path, 0, [0.5, 0.9, 1.0, 0.9])
    thread.join(timeout=30)
    assert not thread.is_alive() and result["rc"] == 0
    record = json.loads((tmp_path / STOPPED_EARLY).read_text())
    assert record["met_at"] == {"worker-0": {"epoch": 3, "episodes": 400}}
    assert finished(tmp_path, epochs=100, workers=1)


def test_push_progress_tells_pushes_towards_the_goal_from_pushes_away():
    steps = np.linspace(0, 1, 11)[:, None]
    towards = steps * [0.0, 0.20, 0.0]  # 20 cm straight at the goal
    away = steps * [0.0, -0.15, 0.0]  # 15 cm the other way
    still = np.zeros((11, 3))
    short = np.vstack(
        [steps[:6] * [0.0, 0.30, 0.0], np.tile([0.0, 0.27, 0.0], (5, 1))]
    )  # 5 steps, then padding at the goal
    achieved = np.stack([towards, away, still, short])
    lengths = np.array([10, 10, 10, 5])
    goals = np.array([[0.0, 0.27, 0.0]] * 4)
    r = push_progress(achieved, lengths, goals, far_m=0.10)
    assert r["far_pushes"] == 3 and r["far_towards_goal"] == pytest.approx(2 / 3)
    assert r["progress_best_m"] == pytest.approx(0.20)  # not 0.27: the padding that sits on the goal is ignored
    assert push_progress(achieved[2:3], lengths[2:3], goals[2:3], 0.10)["far_pushes"] == 0
    # A maze's 2-D goals (x, y): the same moves give the same figures.
    assert push_progress(achieved[..., :2], lengths, goals[:, :2], far_m=0.10) == r


def test_flip_stats_count_only_the_steps_each_episode_played():
    flipped = np.array(
        [[False, False, True, True, True], [False, False, False, True, True]]
    )  # the second one's last 2 steps are padding
    r = flip_stats(flipped, np.array([4, 2]))
    assert r["ended_upside_down"] == 0.5 and r["ever_flipped"] == 0.5 and r["median_first_flip_step"] == 2
    assert r["steps_upside_down"] == pytest.approx(3 / 8)


def test_the_start_corridor_runs_east_on_the_u_and_west_on_the_g():
    from agent_worker.mazes import G_MAP, U_MAP

    direction, cells = start_corridor(U_MAP)
    assert direction.tolist() == [1.0, 0.0] and cells == 2
    direction, cells = start_corridor(G_MAP)
    assert direction.tolist() == [-1.0, 0.0] and cells == 3
    north = [[1, 1, 1], [1, 0, 1], [1, 0, 1], [1, "r", 1], [1, 1, 1]]  # rows run north to south
    direction, cells = start_corridor(north)
    assert direction.tolist() == [0.0, 1.0] and cells == 2


def test_the_reach_probe_judges_the_goal_it_placed_not_the_envs():
    # A policy that never acts leaves the point where it starts: a goal placed there is met, one placed 0.8 m
    # down the corridor is not, and the env's own goal (a cell or more away) would have been met by neither.
    from agent_worker.config import WorkerConfig
    from agent_worker.loop import Worker

    worker = Worker(WorkerConfig(env="PointMazeU-v3", buffer_size=1000, tensorboard=False, rollouts=1))
    for p in worker.agent.actor.net[-1].parameters():
        p.data.zero_()
    east = np.array([1.0, 0.0])
    here = play(worker, 0.0, east, episodes=2)
    assert here["success"] == 1.0 and here["final_m_median"] < 1e-6
    away = play(worker, 0.8, east, episodes=2)
    assert away["success"] == 0.0 and away["start_m"] == pytest.approx(0.8) and away["final_m_median"] > 0.79


def test_subgoal_reach_counts_the_subgoals_passed_before_the_object_moves():
    starts = np.zeros((2, 3))
    goals = np.array([[0.3, 0.0, 0.0], [0.0, 0.3, 0.0]])
    subgoals = np.stack([np.outer([0.05, 0.1, 0.15, 0.2], g / 0.3) for g in goals])  # 5, 10, 15, 20 cm on the way
    r = subgoal_reach(starts, goals, subgoals, threshold=0.1)
    assert r["passed_at_start"] == 0.5  # 5 and 10 cm: the threshold is inclusive, like the worker's switch
    np.testing.assert_allclose(r["distance_from_start"], [0.05, 0.1, 0.15, 0.2])
    assert r["last_to_goal"] == pytest.approx(0.1) and r["start_to_goal"] == pytest.approx(0.3)


def test_a_subgoal_storing_variant_passes_the_flag_to_its_workers_only():
    args = Args(
        tasks=["RestrictedFetchPush-v4"],
        methods=["her", "hp-time"],
        seeds=[0],
        warmup_episodes=50,
        stored_goal=StoredGoal.SUBGOAL,
        out=Path("/tmp/x"),
    )
    her, hp = runs_for(args)
    assert her.run_dir == Path("/tmp/x/RestrictedFetchPush-v4/her/seed0") and not any(
        "stored-goal" in f for f in her.flags
    )
    assert hp.run_dir == Path("/tmp/x/RestrictedFetchPush-v4/hp-time-w50-sg/seed0")
    assert "--worker-args=--stored-goal subgoal" in hp.flags


def test_the_plan_runs_the_methods_of_one_seed_together():
    plan = runs_for(
        Args(tasks=["RestrictedFetchPush-v4"], methods=["her", "hp-time"], seeds=[2, 0], warmup_episodes=50)
    )
    assert [(r.seed, r.label) for r in plan] == [(2, "her"), (2, "hp-time-w50"), (0, "her"), (0, "hp-time-w50")]


def test_a_command_for_some_of_the_runs_leaves_the_report_of_all_of_them_alone(tmp_path, capsys):
    task_dir = tmp_path / "RestrictedFetchPush-v4"
    for seed in (0, 1):
        write_metrics(task_dir / "her" / f"seed{seed}", 0, [0.0, 0.1 * (seed + 1)])
    # Both runs have their 2 epochs, so nothing is started: the command only aggregates.
    main(Args(tasks=["RestrictedFetchPush-v4"], methods=["her"], seeds=[1], epochs=2, out=tmp_path))
    assert not (task_dir / "report.md").exists()
    assert "report not written" in capsys.readouterr().out
    for seed in (0, 1):  # nor a command for some of the methods
        write_metrics(task_dir / "hp-time-w50" / f"seed{seed}", 0, [0.0, 0.0])
    main(Args(tasks=["RestrictedFetchPush-v4"], methods=["her"], seeds=[0, 1], epochs=2, out=tmp_path))
    assert not (task_dir / "report.md").exists() and "hp-time-w50/seed0" in capsys.readouterr().out
    main(
        Args(
            tasks=["RestrictedFetchPush-v4"],
            methods=["her", "hp-time"],
            seeds=[0, 1],
            epochs=2,
            warmup_episodes=50,
            out=tmp_path,
        )
    )
    summary = json.loads((task_dir / "summary.json").read_text())
    assert summary["her"]["success_mean"][-1] == pytest.approx(0.15)
    # --aggregate-only takes the seeds it is given, on purpose.
    main(
        Args(tasks=["RestrictedFetchPush-v4"], methods=["her"], seeds=[1], epochs=2, out=tmp_path, aggregate_only=True)
    )
    assert json.loads((task_dir / "summary.json").read_text())["her"]["success_mean"][-1] == pytest.approx(0.2)


def test_the_direct_report_takes_hp_runs_without_subgoals_and_her_runs_as_they_are(tmp_path):
    from experiments import ReportedSuccess, main

    task_dir = tmp_path / "RestrictedFetchPush-v4"
    write_metrics(task_dir / "her" / "seed0", 0, [0.0, 0.2])
    hp = task_dir / "hp-time-w50" / "seed0" / "worker-0" / "metrics.jsonl"
    hp.parent.mkdir(parents=True)
    hp.write_text(
        "".join(
            json.dumps(
                {
                    "epoch": i,
                    "episodes": 100 * (i + 1),
                    "test_success": 0.3,
                    "test_success_direct": d,
                    "env_steps_per_s": 100.0,
                }
            )
            + "\n"
            for i, d in enumerate([0.5, 0.9])
        )
    )
    args = dict(
        tasks=["RestrictedFetchPush-v4"],
        methods=["her", "hp-time"],
        seeds=[0],
        epochs=2,
        warmup_episodes=50,
        out=tmp_path,
        aggregate_only=True,
    )
    main(Args(**args, report_success=ReportedSuccess.DIRECT))
    direct = json.loads((tmp_path / "RestrictedFetchPush-v4-direct" / "summary.json").read_text())
    assert direct["hp-time-w50"]["success_per_run"] == [[0.5, 0.9]]
    assert direct["her"]["success_per_run"] == [[0.0, 0.2]]
    main(Args(**args))
    planned = json.loads((task_dir / "summary.json").read_text())
    assert planned["hp-time-w50"]["success_per_run"] == [[0.3, 0.3]]


def test_a_run_held_by_another_command_is_not_run_twice(tmp_path):
    run_dir = tmp_path / "hp-time" / "seed0"
    with run_lock(run_dir) as first:
        with run_lock(run_dir) as second:
            assert first and not second
    with run_lock(run_dir) as again:  # released when its holder is done
        assert again
    assert not run_dir.exists()  # hp-run makes the run directory itself


def test_the_comparison_and_the_k_ablation_do_not_hold_back_each_others_report(tmp_path, capsys):
    from experiments import main

    task_dir = tmp_path / "FetchPush-v4"
    for method in ("her", "hp-time-w50", "hp-route-w50", "k1-w50", "k2-w50", "k3-w50", "k5-w50"):
        write_metrics(task_dir / method / "seed0", 0, [0.0, 0.5])  # every run done, so nothing is started
    main(Args(tasks=["FetchPush-v4"], seeds=[0], epochs=2, ablation_k=True, warmup_episodes=50, out=tmp_path))
    assert (tmp_path / "FetchPush-v4-k-ablation" / "report.md").exists()  # hp-route is not one of its runs
    main(
        Args(
            tasks=["FetchPush-v4"],
            methods=["her", "hp-time", "hp-route"],
            seeds=[0],
            epochs=2,
            warmup_episodes=50,
            out=tmp_path,
        )
    )
    assert (task_dir / "report.md").exists()  # nor are the ablation's k<N> runs the comparison's
    write_metrics(task_dir / "k1-w50" / "seed1", 0, [0.0, 0.5])  # but another seed of a k is the ablation's
    (tmp_path / "FetchPush-v4-k-ablation" / "report.md").unlink()
    capsys.readouterr()
    main(Args(tasks=["FetchPush-v4"], seeds=[0], epochs=2, ablation_k=True, warmup_episodes=50, out=tmp_path))
    assert not (tmp_path / "FetchPush-v4-k-ablation" / "report.md").exists()
    assert "k1-w50/seed1" in capsys.readouterr().out


def test_the_k_ablation_report_averages_each_seed_over_the_budget(tmp_path):
    from experiments import main

    task_dir = tmp_path / "FetchPush-v4"
    write_metrics(task_dir / "her" / "seed0", 0, [0.0, 0.2, 0.4, 0.6])
    write_metrics(task_dir / "k1-w50" / "seed0", 0, [0.0, 1.0, 1.0, 1.0])
    write_metrics(task_dir / "k2-w50" / "seed0", 0, [0.0, 0.9, 0.9, 1.0])
    write_metrics(task_dir / "k3-w50" / "seed0", 0, [0.0, 0.1])  # still running: no figure yet
    write_metrics(task_dir / "hp-time-w50" / "seed0", 0, [0.1, 0.9, 0.9, 0.9])
    main(
        Args(
            tasks=["FetchPush-v4"],
            seeds=[0],
            epochs=6,
            ablation_k=True,
            warmup_episodes=50,
            out=tmp_path,
            aggregate_only=True,
            stop_at_success=0.9,
            stop_patience=3,
        )
    )
    out = tmp_path / "FetchPush-v4-k-ablation"
    rows = {r["k"]: r for r in json.loads((out / "k_ablation.json").read_text())}
    assert sorted(rows) == [0, 1, 2, 3, 4] and rows[0]["budget_episodes"] == 600
    assert rows[0]["seeds"]["0"][0] is None  # HER ended short of 6 epochs below the rule's level
    assert rows[1]["seeds"]["0"][0] == pytest.approx(5 / 6)  # held at 1.0 for the 2 epochs it skipped
    assert rows[2]["seeds"]["0"][0] == pytest.approx((0.0 + 0.9 + 0.9 + 1.0 + 2 * (0.9 + 0.9 + 1.0) / 3) / 6)
    assert rows[3]["seeds"]["0"] == [None, 200]
    assert rows[4]["method"] == "k4-w50" and rows[4]["seeds"]["0"][0] == pytest.approx((0.1 + 5 * 0.9) / 6)
    report = (out / "report.md").read_text()
    assert "| 3 | k3-w50 | 0 of 1 | seed 0: - (at 200 episodes) | - |" in report
    assert (out / "k_ablation.png").stat().st_size > 0


def test_epochs_no_checkpoint_covers_are_set_aside_before_the_stop_rule_can_read_them(tmp_path):
    write_metrics(tmp_path, 0, [1.0, 1.0, 1.0])  # a part-done run from a clone: its checkpoint is not there
    set_aside_unresumable_epochs(tmp_path, workers=1)
    assert met_stop_rule(tmp_path, workers=1, threshold=0.9, patience=3) is None
    assert len((tmp_path / "worker-0" / "metrics.superseded-1.jsonl").read_text().splitlines()) == 3


def test_a_run_another_command_finished_after_this_one_began_is_not_launched(tmp_path, monkeypatch, capsys):
    from experiments import main

    task_dir = tmp_path / "RestrictedFetchPush-v4"
    launched = []

    def fake_run(self, args, cmd, run_dir):
        launched.append(run_dir.name)
        write_metrics(run_dir, 0, [0.0, 0.1])
        # Meanwhile another command stops seed 1 by the stop rule, one epoch short of the budget.
        write_metrics(task_dir / "her" / "seed1", 0, [1.0])
        (task_dir / "her" / "seed1" / STOPPED_EARLY).write_text("{}")
        return 0

    monkeypatch.setattr(RunPool, "run_until_done", fake_run)
    main(Args(tasks=["RestrictedFetchPush-v4"], methods=["her"], seeds=[0, 1], epochs=2, out=tmp_path))
    assert launched == ["seed0"]
    assert f"skipped, another command finished it: {task_dir / 'her' / 'seed1'}" in capsys.readouterr().out
