"""The planner's per-task book: training groups read from the episodes' info, without Zenoh."""

import logging

import pytest

from planner_service.tasks import MAX_GROUPS_PER_TASK, TaskBook, TaskState


def group(gid, rank, size):
    return {"group": gid, "group_rank": rank, "group_size": size, "had_plan": False}


def test_members_of_a_group_are_listed_by_rank():
    ts = TaskState("FetchPush-v4")
    ts.note_group("w1", group("g", 1, 2))
    ts.note_group("w0", group("g", 0, 2))
    ts.note_group("w0", group("g", 0, 2))  # the same member again changes nothing
    ts.note_group("lone", {"had_plan": True})  # a lone worker sends no group
    assert ts.stats()["groups"] == {"g": {"size": 2, "members": {"w0": 0, "w1": 1}}}
    assert list(ts.stats()["groups"]["g"]["members"]) == ["w0", "w1"]


def test_a_rank_taken_over_or_dropped_by_a_smaller_group_leaves_the_list():
    ts = TaskState("t")
    for w, r in (("a", 0), ("b", 1), ("c", 2)):
        ts.note_group(w, group("g", r, 3))
    ts.note_group("d", group("g", 1, 3))  # b's rank is now d's (a member replaced after a restart)
    assert ts.stats()["groups"]["g"]["members"] == {"a": 0, "d": 1, "c": 2}
    ts.note_group("a", group("g", 0, 2))  # re-formed as a group of 2: rank 2 is gone
    assert ts.stats()["groups"]["g"] == {"size": 2, "members": {"a": 0, "d": 1}}


def test_malformed_group_info_is_counted_and_ignored():
    ts = TaskState("t")
    bad = [
        group("", 0, 2),
        group("x" * 129, 0, 2),
        group("g\x00", 0, 2),
        group("g", 2, 2),
        group("g", -1, 2),
        group("g", True, 2),
        group("g", 0, 10**9),
        {"group": 7, "group_rank": 0, "group_size": 2},
        {"group": "g"},
    ]
    for info in bad:
        ts.note_group("w", info)
    assert ts.stats()["groups"] == {} and ts.stats()["bad_group_info"] == len(bad)


def test_groups_per_task_are_bounded_oldest_forgotten_first():
    ts = TaskState("t")
    for i in range(MAX_GROUPS_PER_TASK + 5):
        ts.note_group(f"w{i}", group(f"g{i}", 0, 2))
    ts.note_group("w5", group("g5", 0, 2))  # heard again: now the newest
    names = list(ts.stats()["groups"])
    assert len(names) == MAX_GROUPS_PER_TASK and names[-1] == "g5" and "g4" not in names and "g6" in names


def test_rejects_never_create_tasks_and_land_under_existing_ones():
    book = TaskBook()
    book.create("FetchPush-v4")
    book.reject("FetchPush-v4", "non_finite", "nan")
    for i in range(1000):  # 1,000 junk puts on 1,000 names made 1,000 tasks before
        book.reject(f"junk{i}", "not_msgpack", "junk")
    book.reject(None, "bad_key", "wildcard")
    assert dict(book.find("FetchPush-v4").rejected) == {"non_finite": 1}
    assert dict(book.invalid) == {"not_msgpack": 1000, "bad_key": 1} and set(book.tasks) == {"FetchPush-v4"}


def test_tasks_are_capped_and_named_safely():
    book = TaskBook(max_tasks=2)
    assert book.create("a") is not None and book.create("b") is not None
    assert book.create("c") is None and book.create("a") is book.find("a")
    with pytest.raises(ValueError):
        book.create("..")


def test_rejections_are_logged_in_full_a_few_times_then_summed(caplog):
    book = TaskBook()
    with caplog.at_level(logging.WARNING, logger="hp.planner"):
        for _ in range(20_000):
            book.reject(None, "not_msgpack", "junk\x00\u202e")
        book.log_summary(force=True)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == TaskBook.LOG_FIRST + 1, lines
    assert lines[-1].endswith(f"not_msgpack {20_000 - TaskBook.LOG_FIRST}")
    assert all("\x00" not in x and "\u202e" not in x for x in lines)  # control characters are escaped
    assert book.invalid["not_msgpack"] == 20_000


def test_ingest_refuses_a_task_beyond_the_cap_with_a_code():
    import numpy as np

    from planner_service.ingest import Ingest
    from planner_service.planner import PlannerHyperParams, PlannerSettings
    from protocol import codec
    from protocol import messages as m

    book = TaskBook(max_tasks=1)
    ingest = Ingest(
        book,
        lambda task, d, radius, angle: PlannerSettings.for_task(PlannerHyperParams(), d, radius, angle),
        1 << 20,
        100,
        on_qualified=lambda: None,
        on_gap=lambda task, wid: None,
    )
    ag = np.linspace(0, 1, 9, dtype=np.float32).reshape(3, 3)
    for task in ("FetchPush-v4", "FetchSlide-v4"):
        ingest.submit_payload(task, codec.encode(m.EpisodeMsg(task, "w0", 0, ag, ag[-1], True, 2)))
    assert set(book.tasks) == {"FetchPush-v4"} and dict(book.invalid) == {"too_many_tasks": 1}
    assert ingest.queue.qsize() == 1


def test_goal_bounds_learn_a_box_then_refuse_what_leaves_it_far():
    import numpy as np

    from planner_service.plausible import ABS_LIMIT, LEARN_EPISODES, GoalBounds

    rng = np.random.default_rng(0)
    b = GoalBounds(3)
    assert not b.admits(np.full((2, 3), 2 * ABS_LIMIT)) and b.admits(np.full((2, 3), 1e5))  # before learning
    for _ in range(LEARN_EPISODES):
        ag = rng.uniform([1.0, 0.4, 0.4], [1.6, 1.1, 0.5], (51, 3))
        assert b.admits(ag)
        b.observe(ag)
    lo, hi = b.box()
    assert np.all(b.hi - b.lo < 1)  # so the margin is 10 x 1 on each side
    assert np.allclose(lo, b.lo - 10) and np.allclose(hi, b.hi + 10)
    assert b.admits(np.full((2, 3), 5.0)) and not b.admits(np.array([[1.3, 0.7, 0.45], [1e3, 0.7, 0.45]]))
    c = GoalBounds(3)
    c.load(b.state())
    assert np.array_equal(c.box()[0], lo) and c.learned


def test_a_thousand_absurd_episodes_leave_the_plans_where_they_were():
    import numpy as np

    from planner_service.ingest import Ingest
    from planner_service.planner import PlannerSettings
    from protocol import codec
    from protocol import messages as m

    book = TaskBook()
    settings = PlannerSettings(
        goal_dim=3, k=2, warmup_episodes=30, min_train_steps=50, batch_size=16, buffer_episodes=100
    )
    ingest = Ingest(
        book,
        lambda task, d, radius, angle: settings,
        1 << 20,
        10_000,
        on_qualified=lambda: None,
        on_gap=lambda t, w: None,
    )
    rng = np.random.default_rng(0)

    def episode(seq, scale=1.0):
        start = rng.uniform(-0.5, 0.5, 3)
        ag = np.linspace(start, start + 0.3, 11).astype(np.float32) * scale
        return codec.decode_episode(codec.encode(m.EpisodeMsg("T", "w", seq, ag, ag[-1], True, 10)))

    for seq in range(40):
        ingest.apply(episode(seq))
    p = book.find("T").planner
    for _ in range(50):
        p.train_step()
    p.publish()
    before, stats_before = p.plan(np.zeros(3), np.ones(3)), dict(book.find("T").stats())
    for seq in range(40, 1040):
        ingest.apply(episode(seq, scale=1e30 if seq % 2 else 1e3))
    after = p.plan(np.zeros(3), np.ones(3))
    assert (
        np.array_equal(before[0], after[0])
        and p.filled == stats_before["buffer_fill"]
        and p.budget == stats_before["pending_updates"]
    )
    assert book.find("T").stats()["rejected"] == {"implausible": 1000}
    assert np.all(np.abs(p.norm.mean) < 1)  # the normaliser never saw them


def test_the_ingest_queue_is_bounded_in_bytes():
    import numpy as np

    from planner_service.ingest import Ingest
    from planner_service.planner import PlannerHyperParams, PlannerSettings
    from protocol import codec
    from protocol import messages as m

    book = TaskBook()
    ag = np.zeros((1001, 3), np.float32)  # 12,012 bytes of achieved goals
    ingest = Ingest(
        book,
        lambda task, d, radius, angle: PlannerSettings.for_task(PlannerHyperParams(), d, radius, angle),
        1 << 20,
        1000,
        on_qualified=lambda: None,
        on_gap=lambda task, wid: None,
        max_queue_bytes=30_000,
    )
    for seq in range(3):
        ingest.submit_payload("T", codec.encode(m.EpisodeMsg("T", "w0", seq, ag, ag[-1], True, 1000)))
    assert ingest.queue.qsize() == 2 and ingest.queued_bytes == 2 * ag.nbytes
    assert dict(book.find("T").rejected) == {"overloaded": 1}
    ingest.stop()
    ingest.run()  # applies the two, then stops
    assert ingest.queued_bytes == 0 and book.find("T").received == 2


def test_each_task_gets_the_papers_k_by_its_goals_unless_one_is_set():
    from planner_service.planner import PlannerHyperParams, PlannerSettings

    paper = PlannerHyperParams()  # k None: by the task's goals
    assert [PlannerSettings.for_task(paper, d).k for d in (7, 3, 2)] == [2, 4, 4]  # Hand, Fetch, maze
    assert PlannerSettings(goal_dim=7).k == 2
    assert [PlannerSettings.for_task(PlannerHyperParams(k=3), d).k for d in (7, 3)] == [3, 3]  # the service's k
    assert PlannerSettings.for_task(PlannerHyperParams(k=3), 7, overrides={"k": 5}).k == 5  # the task's own wins


def test_task_settings_are_parsed_strictly():
    from planner_service.planner import PlannerHyperParams, PlannerSettings, Strategy, parse_task_settings

    got = parse_task_settings(
        [
            "HandManipulateBlockRotateZ-v1:k=2,warmup-episodes=100,strategy=route",
            "PointMazeU-v3:distance_threshold=0.45",
        ]
    )
    assert got == {
        "HandManipulateBlockRotateZ-v1": {"k": 2, "warmup_episodes": 100, "strategy": Strategy.route},
        "PointMazeU-v3": {"distance_threshold": 0.45},
    }
    s = PlannerSettings.for_task(PlannerHyperParams(), 7, 0.02, 0.2, got["HandManipulateBlockRotateZ-v1"])
    assert (s.k, s.warmup_episodes, s.strategy, s.distance_threshold, s.rotation_threshold) == (
        2,
        100,
        Strategy.route,
        0.02,
        0.2,
    )
    over = PlannerSettings.for_task(PlannerHyperParams(), 2, 0.3, None, got["PointMazeU-v3"])
    assert over.distance_threshold == 0.45  # the operator's setting wins over what the worker declared
    for bad, why in (
        ("T", "expected TASK:field=value"),
        ("T:lr=0.1", "is not field=value"),
        ("T:k=two", "k='two'"),
        ("T:k=0", "k must be >= 1"),
        ("T:strategy=zigzag", "strategy='zigzag'"),
        ("T:goal_dim=0", "goal_dim must be in 1..64"),
        ("T:goal_dim=65", "goal_dim must be in 1..64"),
    ):
        with pytest.raises(ValueError, match=why):
            parse_task_settings([bad])
    with pytest.raises(ValueError, match="given twice"):
        parse_task_settings(["T:k=2", "T:k=3"])


# ---- where a task's goals come from: the known-env table, --task-settings, else its first episode (capped) ----
def _ingest(catalog, max_unknown_tasks=4):
    from planner_service.ingest import Ingest

    book = TaskBook(max_unknown_tasks=max_unknown_tasks, declared=catalog.declared)
    return book, Ingest(
        book,
        catalog.settings,
        1 << 20,
        1000,
        on_qualified=lambda: None,
        on_gap=lambda t, w: None,
        goal_dim_for=catalog.goal_dim,
        goals_source=catalog.source,
    )


def _episode(task, seq, d, **info):
    import numpy as np

    from protocol import codec
    from protocol import messages as m

    ag = np.linspace(np.zeros(d), np.ones(d), 11).astype(np.float32)
    return codec.encode(m.EpisodeMsg(task, "w0", seq, ag, ag[-1], True, 10, info=info))


def _catalog(task_settings=()):
    from planner_service.planner import PlannerHyperParams, parse_task_settings
    from planner_service.tasks import TaskCatalog

    return TaskCatalog(PlannerHyperParams(), parse_task_settings(list(task_settings)))


def test_a_wrong_first_episode_cannot_squat_a_known_task():
    book, ingest = _ingest(_catalog())
    ingest.submit_payload("FetchPush-v4", _episode("FetchPush-v4", 0, 5, distance_threshold=0.3))  # 5-D goals
    ingest.apply(ingest.queue.get())
    ts = book.find("FetchPush-v4")
    assert ts.planner is None and dict(ts.rejected) == {"goal_size_mismatch": 1}
    ingest.submit_payload("FetchPush-v4", _episode("FetchPush-v4", 1, 3, distance_threshold=0.3))  # a wrong radius
    ingest.apply(ingest.queue.get())
    s = ts.planner.s
    assert (s.goal_dim, s.distance_threshold, s.rotation_threshold, s.k) == (3, 0.05, None, 4)  # the table's
    assert ts.received == 1 and ts.threshold_mismatch == 1  # the episode is good, its radius counted, not taken


def test_the_operator_fixes_an_unknown_envs_goals_with_task_settings():
    book, ingest = _ingest(_catalog(["MyArm-v0:goal_dim=4,distance_threshold=0.02"]), max_unknown_tasks=0)
    for seq, d in enumerate((2, 4)):
        ingest.submit_payload("MyArm-v0", _episode("MyArm-v0", seq, d, distance_threshold=0.5))
        ingest.apply(ingest.queue.get())
    ts = book.find("MyArm-v0")  # named by the operator: no unknown task, even with a cap of 0
    assert (ts.planner.s.goal_dim, ts.planner.s.distance_threshold) == (4, 0.02)
    assert dict(ts.rejected) == {"goal_size_mismatch": 1} and ts.received == 1


def test_unknown_tasks_are_capped_known_and_named_ones_are_not():
    book, ingest = _ingest(_catalog(["Named-v0:k=2"]), max_unknown_tasks=2)
    for task in ("A-v0", "B-v0", "C-v0", "FetchReach-v4", "PointMazeU-v3", "Named-v0"):
        ingest.submit_payload(task, _episode(task, 0, 2 if "Maze" in task else 3))
    assert set(book.tasks) == {"A-v0", "B-v0", "FetchReach-v4", "PointMazeU-v3", "Named-v0"}
    assert dict(book.invalid) == {"too_many_tasks": 1} and "--max-unknown-tasks" in book.full_reason("C-v0")
    # The first episode of an unknown task still decides its goals.
    while not ingest.queue.empty():
        ingest.apply(ingest.queue.get())
    assert book.find("A-v0").planner.s.goal_dim == 3


def test_the_known_env_table_holds_what_the_envs_say():
    from agent_worker.envs import env_info, make_env
    from planner_service.known_tasks import KNOWN_TASKS

    for task, goals in KNOWN_TASKS.items():
        env = make_env(task, seed=0)
        info = env_info(env)
        env.close()
        assert (info.goal_dim, info.distance_threshold, info.rotation_threshold) == (
            goals.goal_dim,
            goals.distance_threshold,
            goals.rotation_threshold,
        ), task


def _saved_task(root, task, goal_dim, distance_threshold):
    """A task checkpoint as the service writes it, of the given goals."""
    import threading

    from planner_service.planner import PlannerHyperParams, PlannerSettings, TaskPlanner
    from planner_service.plausible import GoalBounds
    from planner_service.recovery import Checkpoints
    from planner_service.tasks import TaskState

    ts = TaskState(task)
    ts.planner = TaskPlanner(PlannerSettings.for_task(PlannerHyperParams(), goal_dim, distance_threshold))
    ts.bounds = GoalBounds(goal_dim)
    ts.received = 7
    Checkpoints(root, TaskBook(), threading.Lock(), False, lambda *a: None).save(ts)


def _restore(root, catalog=None):
    import threading

    from planner_service.recovery import Checkpoints

    catalog = catalog or _catalog()
    book = TaskBook(declared=catalog.declared)
    Checkpoints(root, book, threading.Lock(), False, catalog.settings, catalog.goal_dim).restore()
    return book


def test_a_checkpointed_squat_is_set_aside_and_wrong_thresholds_corrected_on_restore(tmp_path, caplog):
    _saved_task(tmp_path, "FetchPush-v4", 5, 0.05)  # squatted: 5-D goals for a 3-D env
    _saved_task(tmp_path, "FetchSlide-v4", 3, 0.3)  # the right size, a wrong radius
    _saved_task(tmp_path, "Mine-v0", 5, 0.3)  # unknown: its checkpoint is its truth
    with caplog.at_level(logging.WARNING, logger="hp.planner"):
        book = _restore(tmp_path)
    assert "FetchPush-v4" not in book.tasks
    assert [p.name.split("-")[0] for p in (tmp_path / "FetchPush-v4").iterdir()] == ["planner.pt.unusable"]
    assert any(
        "has goal size 5, but FetchPush-v4's goals have 3" in r.getMessage() and "starts fresh" in r.getMessage()
        for r in caplog.records
    ), [r.getMessage() for r in caplog.records]
    slide = book.find("FetchSlide-v4")
    assert (slide.planner.s.distance_threshold, slide.received) == (0.05, 7)
    assert (book.find("Mine-v0").planner.s.goal_dim, book.find("Mine-v0").planner.s.distance_threshold) == (5, 0.3)


@pytest.mark.parametrize("damage", ["torn", "garbage", "empty", "wrong_content"])
def test_a_corrupt_planner_checkpoint_gives_a_fresh_start_with_the_reason(tmp_path, caplog, damage):
    import torch

    _saved_task(tmp_path, "FetchPush-v4", 3, 0.05)
    path = tmp_path / "FetchPush-v4" / "planner.pt"
    data = path.read_bytes()
    if damage == "torn":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        path.write_bytes(b"\x00\xffnot a checkpoint" * 100)
    elif damage == "empty":
        path.write_bytes(b"")
    else:  # a readable file that is no planner's state
        torch.save({"planner": {"settings_goal_dim": 3, "model": {}}}, path)
    with caplog.at_level(logging.ERROR, logger="hp.planner"):
        book = _restore(tmp_path)
    assert book.tasks == {}
    [line] = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR and "FetchPush-v4" in r.getMessage()]
    assert str(path) in line and "starts fresh" in line
    assert not path.exists() and len(list(path.parent.glob("planner.pt.unusable-*"))) == 1
    _saved_task(tmp_path, "FetchPush-v4", 3, 0.05)  # the task's next save, then a restart: restored
    assert _restore(tmp_path).find("FetchPush-v4").received == 7
