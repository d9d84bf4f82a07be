"""The planner's per-task book: training groups read from the episodes' info, without Zenoh."""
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
    bad = [group("", 0, 2), group("x" * 129, 0, 2), group("g\x00", 0, 2), group("g", 2, 2), group("g", -1, 2),
           group("g", True, 2), group("g", 0, 10**9), {"group": 7, "group_rank": 0, "group_size": 2},
           {"group": "g"}]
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


def test_rejects_are_counted_under_their_task_or_as_invalid():
    book = TaskBook()
    book.reject("FetchPush-v4", "non_finite", "nan")
    book.reject("bad/task", "bad_field", "slash")
    book.reject(None, "not_msgpack", "junk")
    assert dict(book.get("FetchPush-v4").rejected) == {"non_finite": 1}
    assert dict(book.invalid) == {"bad_field": 1, "not_msgpack": 1} and set(book.tasks) == {"FetchPush-v4"}
