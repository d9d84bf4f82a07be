"""Offline evaluation with a planner checkpoint (hp-eval, no Zenoh) and videos of episodes with their goals drawn."""

from __future__ import annotations

import json

import numpy as np
import pytest
from trained_checkpoints import TASK, train_planner, train_worker

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def gl():
    """Offscreen MuJoCo rendering (MUJOCO_GL=egl, as bench/visualize_subgoals.py); skipped, with the reason, where
    no GL backend works."""
    from agent_worker import video  # noqa: F401  (sets MUJOCO_GL before mujoco loads)
    from agent_worker.envs import make_env

    try:
        env = make_env(TASK, seed=0, render_mode="rgb_array", width=64, height=48)
        env.reset(seed=0)
        frame = env.render()
        env.close()
    except Exception as exc:  # no EGL/OSMesa here
        pytest.skip(f"no offscreen GL backend for MuJoCo ({type(exc).__name__}: {exc})")
    assert frame.shape == (48, 64, 3)


def read_video(path):
    import threading

    import imageio.v3 as iio
    from conftest import wait_for

    threads = threading.active_count()
    frames = iio.imread(path)
    # imageio-ffmpeg's reader leaves its log thread to end with ffmpeg; a later test in this process may fork
    # the planner's trainer, which wants one thread.
    wait_for(lambda: threading.active_count() <= threads, 10)
    return frames


def test_a_fetchreach_episode_is_written_as_an_mp4_with_its_goals_drawn(gl, tmp_path):
    from agent_worker.envs import env_info, make_env
    from agent_worker.video import play_episode, render_with_goals, write_video

    env = make_env(TASK, seed=3, render_mode="rgb_array", width=96, height=64, max_episode_steps=4)
    info = env_info(env)
    rng = np.random.default_rng(0)
    planned = {}

    def plan(start, goal):  # two subgoals on the way, far enough not to be reached at once
        planned["subgoals"] = np.stack([start + (goal - start) / 3, start + 2 * (goal - start) / 3]) + [0, 0, 0.1]
        return planned["subgoals"]

    episode = play_episode(
        env, lambda obs, goal: rng.uniform(-1, 1, 4).astype(np.float32), plan, info.geometry, render=True
    )
    assert episode.steps == 4 and len(episode.frames) == 5
    np.testing.assert_array_equal(episode.subgoals, planned["subgoals"].astype(np.float32))
    path = write_video(episode.frames, tmp_path / "reach.mp4")
    frames = read_video(path)
    assert frames.shape == (5, 64, 96, 3)
    # What was written is what was rendered (H.264 is lossy: close, not equal).
    assert np.abs(frames.astype(float) - np.stack(episode.frames)).mean() < 12
    # The markers are in the picture, and the pursued goal is drawn otherwise than the rest.
    env = make_env(TASK, seed=3, render_mode="rgb_array", width=96, height=64)
    obs, _ = env.reset(seed=3)
    goal, subgoals = obs["desired_goal"], np.stack([obs["achieved_goal"] + [0.1, 0.0, 0.05]])
    bare = np.asarray(env.render()).astype(int)
    first = render_with_goals(env, goal, subgoals, active=0).astype(int)
    last = render_with_goals(env, goal, subgoals, active=1).astype(int)
    env.close()
    assert (np.abs(first - bare).sum(-1) > 60).sum() >= 10
    assert (np.abs(first - last).sum(-1) > 60).sum() >= 5


def test_hp_eval_reports_success_with_and_without_a_planner_checkpoints_subgoals_and_records_videos(
    gl, tmp_path, port, client_session_factory, capsys
):
    from agent_worker.__main__ import EvalConfig, evaluate
    from agent_worker.__main__ import main as worker_main
    from hindsight_planner.__main__ import main as hp_eval

    ckpt = train_worker(tmp_path / "worker-0")
    train_planner(port, tmp_path / "planner", client_session_factory)
    capsys.readouterr()
    hp_eval(
        [
            "--checkpoint",
            str(ckpt),
            "--planner-checkpoint",
            str(tmp_path),
            "--episodes",
            "6",
            "--video",
            str(tmp_path / "videos"),
            "--video-episodes",
            "1",
            "--video-size",
            "96",
            "64",
        ]
    )
    result = json.loads(capsys.readouterr().out)
    assert result["env"] == TASK and result["episodes"] == 6 and result["plan_share"] == 1.0
    assert result["planner_checkpoint"] == str(tmp_path / "planner" / TASK / "planner.pt")
    # Without subgoals it played the starts and goals a plain evaluation plays: the same success.
    plain = evaluate(EvalConfig(checkpoint=ckpt, episodes=6))
    assert plain["success_rate"] == result["success_rate_direct"] and "success_rate_direct" not in plain
    [video] = result["videos"]
    frames = read_video(video)
    assert frames.shape == (51, 64, 96, 3)  # FetchReach's 50 steps and the reset
    # hp-worker eval does not load planner code; it says which command does.
    with pytest.raises(SystemExit) as exit_info:
        worker_main(["eval", "--checkpoint", str(ckpt), "--planner-checkpoint", str(tmp_path)])
    assert exit_info.value.code == 2 and "hp-eval" in capsys.readouterr().err
    # A planner checkpoint that is not there: one line naming it, exit code 2.
    with pytest.raises(SystemExit) as exit_info:
        hp_eval(["--checkpoint", str(ckpt), "--planner-checkpoint", str(tmp_path / "none")])
    assert exit_info.value.code == 2 and f"{tmp_path / 'none'}: no such file" in capsys.readouterr().err


def test_hp_eval_help_documents_its_flags():
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "hindsight_planner", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for flag in (
        "--checkpoint",
        "--planner-checkpoint",
        "--episodes",
        "--video",
        "--video-episodes",
        "--video-size",
        "--reverse-decoding",
    ):
        assert flag in out, flag
    assert "without any service" in out
