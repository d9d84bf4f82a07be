"""Component tests of the planner service with real Zenoh sessions on 127.0.0.1 (multicast off)."""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import wait_for

from planner_service.config import PlannerServiceConfig
from planner_service.planner import PlannerHyperParams
from planner_service.service import PlannerService, run
from protocol import codec, keys
from protocol import messages as m
from protocol.client import PlannerClient
from protocol.zenoh_config import ZenohSettings

TASK = "FetchPush-v4"
pytestmark = pytest.mark.timeout(120)


def service_config(port, **kw) -> PlannerServiceConfig:
    """A small, fast service on loopback; keyword arguments may be service or planner fields. Training runs in a
    thread here (these tests are about ingest, queries and recovery; a trainer process costs each service a
    fork and a torch warm-up): tests/test_trainer_process.py runs the default, a trainer process."""
    planner_fields = {f.name for f in dataclasses.fields(PlannerHyperParams)}
    planner = dict(warmup_episodes=10, updates_per_episode=2, batch_size=32, min_train_steps=1)
    planner.update({k: v for k, v in kw.items() if k in planner_fields})
    base = dict(
        zenoh=ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"]),
        repair_interval_s=0.3,
        status_log_interval_s=1.0,
        checkpoint_every=10_000,
        planner=PlannerHyperParams(**planner),
        trainer="thread",
    )
    base.update({k: v for k, v in kw.items() if k not in planner_fields})
    return PlannerServiceConfig(**base)


def traj(rng, T=20, d=3):
    start = rng.uniform(-1, 1, d)
    end = start + rng.uniform(0.2, 0.5, d)
    return np.linspace(start, end, T + 1).astype(np.float32)


def task_stats(svc, task=TASK):
    ts = svc.tasks.get(task)
    return ts.stats() if ts else {}


def wait_idle(svc, task=TASK):
    assert wait_for(
        lambda: (
            svc.ingest.queue.empty()
            and task_stats(svc, task).get("pending_updates", 1) == 0
            and task_stats(svc, task).get("model_version") == task_stats(svc, task).get("train_steps")
        ),
        30,
    )


def raw_query(session, key, payload, timeout=2.0):
    out = []
    for r in session.get(key, payload=payload, timeout=timeout):
        out.append(("ok", r.ok.payload.to_bytes()) if r.ok is not None else ("err", r.err.payload.to_bytes()))
    return out


def test_publish_query_status_and_presence(port, client_session_factory):
    with PlannerService(service_config(port)) as svc:
        s1, s2 = client_session_factory(port), client_session_factory(port)
        worker = PlannerClient(s1, TASK, worker_id="w0", timeout_s=1.0)
        ctl = PlannerClient(s2, TASK, timeout_s=1.0)
        assert ctl.plan(np.zeros(3), np.ones(3)) is None  # no episodes yet -> unknown_task error reply
        assert ctl.counters["error"] == 1 and ctl.last_error.code == "unknown_task"
        assert ctl.counters["error.unknown_task"] == 1
        rng = np.random.default_rng(0)
        seqs = [worker.publish_episode(traj(rng), np.ones(3), bool(i % 2), epoch=0) for i in range(5)]
        assert seqs == [0, 1, 2, 3, 4]
        assert wait_for(lambda: task_stats(svc).get("episodes_received") == 5)
        assert ctl.plan(np.zeros(3), np.ones(3)) is None and ctl.counters["not_ready"] == 1
        for _ in range(25):
            worker.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: task_stats(svc).get("ready"), 30)
        plan = ctl.plan(np.zeros(3), np.ones(3))
        assert plan is not None and plan.subgoals.shape == (4, 3) and plan.subgoals.dtype == np.float32
        assert plan.model_version >= 1 and ctl.counters["ok"] == 1
        plans = ctl.plan_many(np.zeros((3, 3)), np.ones((3, 3)))
        assert all(p is not None for p in plans)
        wait_idle(svc)
        st = ctl.status()
        t = st["tasks"][TASK]
        assert t["episodes_received"] == 30 and t["qualified"] == 30 and t["buffer_fill"] == 30
        # Every duplicate is an episode the worker resent on a replay request (its announcement may race
        # its first puts), and was counted once: nothing else may arrive twice.
        assert t["duplicates"] == worker.counters["replayed"] and t["missing"] == 0 and t["rejected_total"] == 0
        assert t["train_steps"] == 60 and t["ready"] is True and t["goal_dim"] == 3
        assert t["ready_after"] == {"qualified": 10, "train_steps": 1}  # this test's thresholds, as configured
        assert t["groups"] == {} and t["bad_group_info"] == 0  # a lone worker names no training group
        assert st["workers"] == [f"{TASK}/w0"]
        assert st["memory"]["rss_mib"] > 50 and st["memory"]["heap_trims"] == 0  # run() trims, not the service
        worker.close()
        assert wait_for(lambda: ctl.status()["workers"] == [])


def test_bad_inputs_get_error_codes_and_service_keeps_serving(port, client_session_factory):
    with PlannerService(service_config(port, max_payload_bytes=8192, warmup_episodes=1)) as svc:
        s = client_session_factory(port)
        worker = PlannerClient(s, TASK, worker_id="w0", timeout_s=1.0)
        rng = np.random.default_rng(0)
        worker.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: task_stats(svc).get("ready"), 30)
        key = keys.subgoals_key("hp", TASK)
        good = codec.encode(m.SubgoalRequest(TASK, np.zeros(3), np.ones(3)))
        d = msgpack.unpackb(good, raw=False)

        def pk(**over):
            x = dict(d)
            x.update(over)
            return msgpack.packb({k: v for k, v in x.items() if v is not None}, use_bin_type=True)

        cases = {
            "not_msgpack": b"\xc1\xc1",
            "bad_version": pk(v=99),
            "bad_field": pk(task=None),
            "bad_shape": pk(goal=codec.encode_array(np.zeros((2, 3)))),
            "non_finite": pk(goal=codec.encode_array([0, np.nan, 0])),
            "too_large": b"\x00" * 9000,
            "goal_size_mismatch": codec.encode(m.SubgoalRequest(TASK, np.zeros(2), np.ones(2))),
            "bad_k": pk(k=3),
            "bad_type": codec.encode(m.ErrorReply("x", "y")),
        }
        for code, payload in cases.items():
            replies = raw_query(s, key, payload)
            assert len(replies) == 1 and replies[0][0] == "err", code
            err = codec.decode_error(replies[0][1])
            assert err.code == code, (code, err)
        other = keys.subgoals_key("hp", "Nope-v0")
        replies = raw_query(s, other, codec.encode(m.SubgoalRequest("Nope-v0", np.zeros(3), np.ones(3))))
        assert codec.decode_error(replies[0][1]).code == "unknown_task"
        replies = raw_query(s, key, None)
        assert codec.decode_error(replies[0][1]).code == "bad_field"
        # the service still answers a good query
        assert codec.decode_reply(raw_query(s, key, good)[0][1]).ready

        # bad episodes: counted per code, never stored
        ek = keys.episodes_key("hp", TASK)
        ep = msgpack.unpackb(codec.encode(m.EpisodeMsg(TASK, "raw", 0, traj(rng), np.ones(3), True, 20)), raw=False)

        def ek_payload(**over):
            x = dict(ep)
            x.update(over)
            return msgpack.packb({k: v for k, v in x.items() if v is not None}, use_bin_type=True)

        bad_eps = {
            "not_msgpack": b"nope",
            "bad_version": ek_payload(v=0),
            "bad_field": ek_payload(seq=None),
            "bad_shape": ek_payload(desired_goal=codec.encode_array(np.zeros(5))),
            "non_finite": ek_payload(achieved_goals=codec.encode_array(np.full((3, 3), np.inf))),
            "empty_episode": ek_payload(achieved_goals=codec.encode_array(np.zeros((1, 3))), length=0),
            "too_large": b"\x00" * 9000,
            "goal_size_mismatch": codec.encode(m.EpisodeMsg(TASK, "raw", 1, traj(rng, d=2), np.ones(2), True, 20)),
        }
        for payload in bad_eps.values():
            s.put(ek, payload)
        assert wait_for(lambda: sum(task_stats(svc)["rejected"].values()) == len(bad_eps))
        assert task_stats(svc)["rejected"] == {code: 1 for code in bad_eps}
        assert task_stats(svc)["buffer_fill"] == 1 and task_stats(svc)["episodes_received"] == 1
        # an episode under a key that is not a task at all counts as invalid
        s.put("hp/a/b/episodes", b"x")
        # a foreign controller's plain put of a valid episode is ingested
        s.put(ek, ek_payload(worker_id="foreign", seq=0))
        assert wait_for(lambda: task_stats(svc)["episodes_received"] == 2)
        assert codec.decode_reply(raw_query(s, key, good)[0][1]).ready


def test_wildcards_and_hostile_names_get_one_error_and_make_no_task(port, client_session_factory, tmp_path):
    ckpt_dir = tmp_path / "ckpt"
    with PlannerService(service_config(port, checkpoint_dir=str(ckpt_dir), warmup_episodes=1)) as svc:
        s = client_session_factory(port)
        worker = PlannerClient(s, TASK, worker_id="w0", timeout_s=1.0)
        rng = np.random.default_rng(0)
        worker.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: task_stats(svc).get("ready"), 30)
        good_req = codec.encode(m.SubgoalRequest(TASK, np.zeros(3), np.ones(3)))
        # A wildcard get reaches the subgoal and the status queryables (and the worker's replay cache): one
        # reply in all, an error; before, `hp/**` had status and subgoals answer both.
        for key in ("hp/**", "hp/*", "hp/*/subgoals", "hp/st$*"):
            replies = raw_query(s, key, good_req)
            assert [kind for kind, _ in replies] == ["err"], (key, replies)
            assert [(kind, codec.decode_error(body).code) for kind, body in replies] == [("err", "bad_key")], key
        # No wildcard made the worker resend its cache: what it resent, the service asked for (its presence can
        # race its first put) and counted as duplicates.
        assert worker.counters["replay_wildcard_ignored"] >= 1
        assert wait_for(lambda: task_stats(svc)["duplicates"] == worker.counters["replayed"])
        # A valid episode put on a wildcard key, or on a task named `..` (whose checkpoint would land in the
        # parent directory), is refused, and so is one naming a task with a NUL.
        ep = lambda task, seq: codec.encode(m.EpisodeMsg(task, "w9", seq, traj(rng), np.ones(3), True, 20))  # noqa: E731
        s.put("hp/**", ep(TASK, 0))
        s.put("hp/../episodes", ep("..", 0))
        s.put(keys.episodes_key("hp", TASK), msgpack.packb({**msgpack.unpackb(ep(TASK, 1)), "task": "a\x00b"}))
        # 1,000 junk puts on 1,000 task names make no task (they made 1,000 before).
        for i in range(1000):
            s.put(keys.episodes_key("hp", f"junk{i}"), b"\xc1")
        assert wait_for(lambda: sum(svc.book.invalid.values()) == 4 + 1002, 30), dict(svc.book.invalid)
        assert dict(svc.book.invalid) == {"query:bad_key": 4, "bad_key": 2, "not_msgpack": 1000}
        assert wait_for(lambda: task_stats(svc)["rejected"] == {"bad_field": 1})
        assert set(svc.tasks) == {TASK} and task_stats(svc)["episodes_received"] == 1
        # One episode with seq 2^53 - 1 is a jump, flagged, not 2^53 missing; status still answers.
        worker._seq = 2**53 - 1
        worker.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: task_stats(svc)["seq_jumps"] == 1)
        assert task_stats(svc)["missing"] <= 10_000 and codec.decode_status(raw_query(s, "hp/status", None)[0][1])
        worker.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"] and sorted(p.name for p in ckpt_dir.iterdir()) == [
        TASK,
        "tb",
    ]
    assert [p.name for p in (ckpt_dir / "tb").iterdir()] == [TASK]  # the TensorBoard series: the real task's only


def test_restart_from_checkpoint_same_subgoals_and_buffer(port, client_session_factory, tmp_path):
    cfg = service_config(port, checkpoint_dir=str(tmp_path))
    rng = np.random.default_rng(1)
    with PlannerService(cfg) as svc:
        s = client_session_factory(port)
        w = PlannerClient(s, TASK, worker_id="w0", timeout_s=1.0)
        for _ in range(40):
            w.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: task_stats(svc).get("episodes_received") == 40)
        wait_idle(svc)
        before = w.plan(np.zeros(3), np.ones(3))
        st_before = task_stats(svc)
        w.close()
    assert (tmp_path / TASK / "planner.pt").is_file()
    with PlannerService(cfg) as svc2:
        s2 = client_session_factory(port)
        ctl = PlannerClient(s2, TASK, timeout_s=1.0)
        plans = []  # the new session's routes may take a moment to propagate: ask until answered
        assert wait_for(lambda: plans.append(ctl.plan(np.zeros(3), np.ones(3))) or plans[-1] is not None)
        after = plans[-1]
        st_after = task_stats(svc2)
    assert before is not None and after is not None
    np.testing.assert_array_equal(before.subgoals, after.subgoals)
    assert before.model_version == after.model_version
    for k in ("buffer_fill", "episodes_received", "qualified", "train_steps"):
        assert st_after[k] == st_before[k], k


def test_episodes_published_while_planner_is_down_are_recovered(port, client_session_factory, tmp_path):
    cfg = service_config(port, checkpoint_dir=str(tmp_path), warmup_episodes=10_000)
    svc = PlannerService(cfg)
    svc.start()
    s = client_session_factory(port)
    w = PlannerClient(s, TASK, worker_id="w0", episode_cache_size=10_000)
    rng = np.random.default_rng(2)
    stop = threading.Event()
    sent = []

    def publisher():
        while not stop.is_set():
            sent.append(w.publish_episode(traj(rng, T=10), np.ones(3), False))
            time.sleep(0.002)

    t = threading.Thread(target=publisher)
    t.start()
    try:
        assert wait_for(lambda: task_stats(svc).get("episodes_received", 0) >= 50)
        svc.shutdown()  # the planner goes away (checkpoint written) while the worker keeps publishing
        n_down = len(sent)
        assert wait_for(lambda: len(sent) >= n_down + 100)
        svc = PlannerService(cfg)
        svc.start()
        assert wait_for(lambda: task_stats(svc).get("episodes_received", 0) >= len(sent) - 5, 30)
    finally:
        stop.set()
        t.join()
    total = len(sent)
    assert sent == list(range(total))
    try:
        assert wait_for(lambda: task_stats(svc).get("episodes_received") == total, 30), task_stats(svc)
        st = task_stats(svc)
        assert st["missing"] == 0 and st["rejected_total"] == 0
        assert st["replayed"] >= 100  # the ones put while it was down: no live path could bring them
        assert svc.tasks[TASK].tracker.streams[("w0", w.stream)].hi == total  # every seq 0..total-1 seen once
    finally:
        w.close()
        svc.shutdown()


def test_run_in_thread_and_hp_query(port, client_session_factory, capsys):
    from protocol.query_cli import QueryConfig, main_config

    stop = threading.Event()
    th = threading.Thread(target=run, args=(service_config(port, warmup_episodes=1, heap_trim_interval_s=0.2), stop))
    th.start()
    try:
        s = client_session_factory(port)
        w = PlannerClient(s, TASK, worker_id="w0", timeout_s=1.0)
        rng = np.random.default_rng(0)
        w.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: (w.status() or {}).get("tasks", {}).get(TASK, {}).get("ready"), 30)
        assert wait_for(lambda: (w.status() or {}).get("memory", {}).get("heap_trims", 0) >= 2, 10)  # run() trims
        qc = QueryConfig(task=TASK, start=[0, 0, 0], goal=[1, 1, 1], connect=[f"tcp/127.0.0.1:{port}"])
        assert main_config(qc) == 0
        out = capsys.readouterr().out
        assert out.count("subgoal ") == 4
        assert main_config(QueryConfig(task=TASK, status=True, connect=[f"tcp/127.0.0.1:{port}"])) == 0
        assert '"episodes_received": 1' in capsys.readouterr().out
        assert (
            main_config(QueryConfig(task="Other-v0", start=[0.0], goal=[1.0], connect=[f"tcp/127.0.0.1:{port}"])) == 1
        )
        w.close()
    finally:
        stop.set()
        th.join(30)
    assert not th.is_alive()


def test_hp_planner_sigterm_writes_checkpoint_and_exits_0(port, client_session_factory, tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "planner_service",
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--warmup-episodes",
        "1",
        "--min-train-steps",
        "1",
        "--checkpoint-dir",
        str(tmp_path),
        "--updates-per-episode",
        "2",
        "--batch-size",
        "16",
        "--trainer-priority",
        "normal",
    ]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    try:
        s = client_session_factory(port)  # retries until the planner listens
        w = PlannerClient(s, TASK, worker_id="w0", timeout_s=1.0)
        w.publish_episode(traj(np.random.default_rng(0)), np.ones(3), True)
        assert wait_for(lambda: (w.status() or {}).get("tasks", {}).get(TASK, {}).get("train_steps", 0) >= 2, 30)
        w.close()
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert (tmp_path / TASK / "planner.pt").is_file()
    assert "stopped" in out


def test_client_never_raises_without_a_planner_or_with_a_slow_one(port, client_session_factory):
    import zenoh

    from protocol.zenoh_config import make_zenoh_config

    router = zenoh.open(make_zenoh_config(ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"])))
    try:
        s = client_session_factory(port)
        c = PlannerClient(s, TASK, timeout_s=0.2)
        assert c.plan(np.zeros(3), np.ones(3)) is None
        assert c.counters["no_reply"] == 1
        assert c.status(timeout_s=0.2) is None
        held = []  # a "planner" that never answers: keep the queries alive until the deadline passes
        qa = router.declare_queryable(keys.subgoals_key("hp", TASK), lambda q: held.append(q))
        assert wait_for(lambda: (c.plan(np.zeros(3), np.ones(3)) is None) and c.counters["timeout"] >= 1, 10)
        res = c.plan_many(np.zeros((2, 3)), np.ones((2, 3)), timeout_s=0.1)
        assert res == [None, None]
        qa.undeclare()
        held.clear()
    finally:
        router.close()


def test_an_invalid_episode_in_a_stream_is_not_refetched_forever(port, client_session_factory):
    with PlannerService(service_config(port)) as svc:
        s = client_session_factory(port)
        w = PlannerClient(s, TASK, worker_id="w0")
        rng = np.random.default_rng(0)
        w.publish_episode(traj(rng), np.ones(3), True)
        bad = traj(rng)
        bad[3, 0] = np.nan  # the client does not validate values; the planner rejects it (non_finite)
        w.publish_episode(bad, np.ones(3), True)
        for _ in range(3):
            w.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: task_stats(svc).get("episodes_received") == 4)
        assert task_stats(svc)["rejected"] == {"non_finite": 1}
        # the hole at seq 1 is given up after a few replays and reported as missing
        assert wait_for(
            lambda: task_stats(svc)["missing"] == 1 and svc.tasks[TASK].tracker.streams[("w0", w.stream)].hi == 5, 20
        )
        assert task_stats(svc)["rejected"] == {"non_finite": 1}  # replays are not counted again there,
        assert task_stats(svc)["replay_invalid"].get("non_finite", 0) >= 1  # but in replay_invalid, each time
        w.close()


def _rss_mib() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def test_a_flood_of_junk_keeps_memory_and_log_bounded(port, client_session_factory, caplog):
    with PlannerService(service_config(port)) as svc:
        s = client_session_factory(port)
        rng = np.random.default_rng(0)
        good = PlannerClient(s, TASK, worker_id="w0", timeout_s=1.0)
        good.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: task_stats(svc).get("episodes_received") == 1)
        rss_before = _rss_mib()
        junk = [b"\xc1" * 100, msgpack.packb({"v": 1, "type": "episode"}), msgpack.packb({"v": 7})]
        with caplog.at_level(logging.INFO, logger="hp.planner"):
            for i in range(20_000):
                s.put(
                    keys.episodes_key("hp", f"junk{i % 5000}" if i % 2 else TASK),
                    junk[i % 3],
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
            assert wait_for(lambda: sum(svc.book.invalid.values()) + task_stats(svc)["rejected_total"] == 20_000, 60)
            svc.book.log_summary(force=True)
        rss_growth = _rss_mib() - rss_before
        log_bytes = sum(len(r.getMessage()) for r in caplog.records)
        print(
            f"flood of 20,000 junk puts: RSS +{rss_growth:.1f} MiB, {len(caplog.records)} log lines, {log_bytes} bytes"
        )
        assert set(svc.tasks) == {TASK}  # 5,000 junk task names made no task
        assert log_bytes < 10_000 and rss_growth < 50, (log_bytes, rss_growth)  # 4 MB of log before
        assert good.plan(np.zeros(3), np.ones(3)) is None and good.counters["not_ready"] == 1  # still answering


def test_each_task_qualifies_at_the_radius_its_workers_declare(port, client_session_factory, tmp_path):
    """One planner, a Fetch task (radius 0.05), a maze task (0.45, 2-D goals) and a Hand task (0.01 m and
    0.1 rad, position + quaternion): an episode qualifies when it moves (or turns) by more than 2 x its own
    task's thresholds, the thresholds survive a restart, bad or other ones are counted without costing the
    episode, and the Hand's plans are unit quaternions with w >= 0. With no k set, each task gets the paper's
    by its goals (2 for the Hand's, 4 for Fetch's); the maze has k = 3 of its own (`--task-settings`)."""
    maze, hand = "PointMazeU-v3", "HandManipulateBlockRotateZ-v1"
    cfg = service_config(
        port, checkpoint_dir=str(tmp_path), task_settings=[f"{hand}:warmup_episodes=12", f"{maze}:k=3"]
    )

    def turned(angle, rng):  # the block stays put and turns about z by `angle` over the episode
        t = np.linspace(0, angle, 21)[:, None]
        axis = np.array([0.0, 0.0, 1.0]) if rng is None else rng.standard_normal(3)
        axis = axis / np.linalg.norm(axis)
        q = np.concatenate([np.cos(t / 2), np.sin(t / 2) * axis], axis=1)
        return np.concatenate([np.tile([1.0, 0.87, 0.17], (21, 1)), -q], axis=1).astype(np.float32)  # as -q

    def moved(distance, d):  # a straight line of the given length
        return np.linspace(np.zeros(d), np.full(d, distance / np.sqrt(d)), 21).astype(np.float32)

    with PlannerService(cfg) as svc:
        s = client_session_factory(port)
        fetch_w = PlannerClient(s, TASK, worker_id="fetch", timeout_s=1.0)
        maze_w = PlannerClient(s, maze, worker_id="maze", timeout_s=1.0)
        for _ in range(3):
            fetch_w.publish_episode(moved(0.5, 3), np.ones(3), False, distance_threshold=0.05)  # 0.5 > 0.1
            maze_w.publish_episode(moved(0.5, 2), np.ones(2), False, distance_threshold=0.45)  # 0.5 < 0.9
            maze_w.publish_episode(moved(1.2, 2), np.ones(2), False, distance_threshold=0.45)  # 1.2 > 0.9
        maze_w.publish_episode(moved(1.2, 2), np.ones(2), False, distance_threshold=float("nan"))
        maze_w.publish_episode(moved(1.2, 2), np.ones(2), False, distance_threshold=0.05)
        hand_w = PlannerClient(s, hand, worker_id="hand", timeout_s=1.0)
        rng = np.random.default_rng(0)
        hand_w.publish_episode(
            turned(0.15, None), turned(0.15, None)[-1], False, distance_threshold=0.01, rotation_threshold=0.1
        )  # 0.15 rad < 2 x 0.1: does not qualify
        for _ in range(12):  # 0.5 rad > 2 x 0.1, position still: qualifies, as a turn
            ep = turned(0.5, rng)
            hand_w.publish_episode(ep, ep[-1], False, distance_threshold=0.01, rotation_threshold=0.1)
        assert wait_for(
            lambda: (
                task_stats(svc).get("episodes_received") == 3
                and task_stats(svc, maze).get("episodes_received") == 8
                and task_stats(svc, hand).get("episodes_received") == 13
            )
        )
        fetch, mz, hd = task_stats(svc), task_stats(svc, maze), task_stats(svc, hand)
        assert fetch["distance_threshold"] == 0.05 and fetch["qualified"] == 3 and fetch["rotation_threshold"] is None
        assert mz["distance_threshold"] == 0.45 and mz["qualified"] == 5  # 3 long ones + the 2 with odd radii
        assert mz["bad_threshold_info"] == 1 and mz["threshold_mismatch"] == 1
        assert (hd["distance_threshold"], hd["rotation_threshold"], hd["qualified"]) == (0.01, 0.1, 12)
        assert (hd["k"], hd["ready_after"]["qualified"], fetch["k"], mz["k"]) == (2, 12, 4, 3)
        plans = []
        assert wait_for(
            lambda: (
                plans.append(
                    hand_w.plan(
                        np.concatenate([[1.0, 0.87, 0.17], [1.0, 0, 0, 0]]),
                        np.concatenate([[1.0, 0.87, 0.17], [0.0, 0, 0, 1.0]]),
                    )
                )
                or plans[-1] is not None
            )
        )
        q = plans[-1].subgoals[:, 3:]
        assert q.shape == (2, 4) and np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5) and np.all(q[:, 0] >= 0)
        fetch_w.close()
        maze_w.close()
        hand_w.close()
    with PlannerService(cfg) as svc2:
        assert task_stats(svc2, maze)["distance_threshold"] == 0.45
        assert task_stats(svc2)["distance_threshold"] == 0.05
        assert (task_stats(svc2, hand)["distance_threshold"], task_stats(svc2, hand)["rotation_threshold"]) == (
            0.01,
            0.1,
        )


@pytest.mark.parametrize("kept", ["in memory", "in an outbox"])
def test_a_replay_never_sends_an_episode_ahead_of_its_live_put(port, client_session_factory, tmp_path, kept):
    """A replay query that lands while a worker is publishing waits for the put: the planner must not get
    the episode first by repair and count its live copy as a duplicate (a sound fabric then shows replays)."""
    from protocol.zenoh_config import make_zenoh_config

    router = zenoh.open(make_zenoh_config(ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"])))
    try:
        outbox = tmp_path / "outbox" if kept == "in an outbox" else None
        c = PlannerClient(client_session_factory(port), TASK, worker_id="w0", outbox_dir=outbox)
        events: list[str] = []
        in_put, release = threading.Event(), threading.Event()

        class SlowPublisher:  # a publishing thread preempted just before its put reaches Zenoh
            def put(self, data):
                in_put.set()
                release.wait(10)
                events.append(f"put {codec.decode_episode(data).seq}")

            def undeclare(self):
                pass

        class Query:  # a replay request from the planner, as `_on_replay` sees it
            key_expr = keys.replay_key("hp", TASK, "w0")
            payload = zenoh.ZBytes(codec.encode(m.ReplayRequest(from_seq=0, max_count=10, stream=c.stream)))

            def reply(self, key, data):
                events.append(f"replay {codec.decode_episode(data).seq}")

        c._publisher = SlowPublisher()
        rng = np.random.default_rng(0)
        publishing = threading.Thread(target=c.publish_episode, args=(traj(rng), np.ones(3), True))
        publishing.start()
        assert in_put.wait(10)
        replaying = threading.Thread(target=c._on_replay, args=(Query(),))
        replaying.start()
        replaying.join(0.3)  # it waits for the put (without the lock order it would reply at once)
        release.set()
        publishing.join(10)
        replaying.join(10)
        assert events == ["put 0", "replay 0"]
        assert c.counters["replayed"] == 1
        c.close()
    finally:
        router.close()


OUTBOX_WORKER = textwrap.dedent("""
    import sys, zenoh, numpy as np
    from protocol.client import PlannerClient
    from protocol.zenoh_config import ZenohSettings, make_zenoh_config
    s = zenoh.open(make_zenoh_config(ZenohSettings(mode="peer", connect=[sys.argv[1]], retry_connect=True)))
    c = PlannerClient(s, sys.argv[2], worker_id="w0", outbox_dir=sys.argv[3])
    rng = np.random.default_rng(7)
    print(c.stream, flush=True)
    for line in sys.stdin:  # publish that many episodes, say how many in all
        for _ in range(int(line)):
            start = rng.uniform(-1, 1, 3)
            c.publish_episode(np.linspace(start, start + 0.3, 11).astype(np.float32), np.ones(3), False)
        print(c.counters["published"], flush=True)
""")


def test_a_restarted_worker_with_an_outbox_continues_its_stream_and_what_it_published_unheard_is_replayed(
    port, tmp_path, processes
):
    """A worker publishes while no planner hears it and is SIGKILLed; a new client on its outbox continues the
    same stream, and the planner, back from its checkpoint, gets every episode: the unheard ones by replay."""
    from protocol.zenoh_config import make_zenoh_config

    cfg = service_config(port, checkpoint_dir=str(tmp_path / "planner"), warmup_episodes=10_000)
    endpoint = f"tcp/127.0.0.1:{port}"
    svc = PlannerService(cfg)
    svc.start()
    worker = subprocess.Popen(
        [sys.executable, "-c", OUTBOX_WORKER, endpoint, TASK, str(tmp_path / "outbox")],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    processes.append(worker)
    stream = worker.stdout.readline().strip()
    worker.stdin.write("5\n")
    worker.stdin.flush()
    assert worker.stdout.readline().strip() == "5"
    assert wait_for(lambda: task_stats(svc).get("episodes_received") == 5, 30), task_stats(svc)
    svc.shutdown()  # the planner goes away (its checkpoint knows seqs 0..4 of the stream)
    worker.stdin.write("40\n")  # published with nobody to hear them: Zenoh drops them
    worker.stdin.flush()
    assert worker.stdout.readline().strip() == "45"
    worker.send_signal(signal.SIGKILL)
    worker.wait()

    session = zenoh.open(make_zenoh_config(ZenohSettings(mode="peer", connect=[endpoint], retry_connect=True)))
    try:
        again = PlannerClient(session, TASK, worker_id="w0", outbox_dir=tmp_path / "outbox")
        assert again.stream == stream  # the same stream goes on, after the last seq the killed worker put
        svc = PlannerService(cfg)
        svc.start()
        try:
            assert wait_for(lambda: task_stats(svc).get("episodes_received") == 45, 60), task_stats(svc)
            rng = np.random.default_rng(3)
            assert [again.publish_episode(traj(rng, T=10), np.ones(3), False) for _ in range(5)] == list(range(45, 50))
            assert wait_for(lambda: task_stats(svc).get("episodes_received") == 50, 30), task_stats(svc)
            st = task_stats(svc)
            assert st["missing"] == 0 and st["rejected_total"] == 0, st
            assert st["replayed"] >= 40, st  # the 40 nobody heard came by replay, from the new client's outbox
            assert again.counters["replayed"] >= 40
            assert set(svc.tasks[TASK].tracker.streams) == {("w0", stream)}  # one stream, not one per process
            assert svc.tasks[TASK].tracker.streams[("w0", stream)].hi == 50  # every seq 0..49 seen once
        finally:
            again.close()
            svc.shutdown()
    finally:
        session.close()
