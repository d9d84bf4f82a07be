import re
from pathlib import Path

import msgpack
import numpy as np
import pytest

from protocol import PROTOCOL_VERSION, codec, keys
from protocol import messages as m
from protocol.messages import ProtocolError

ROOT = Path(__file__).resolve().parents[1]


def episode(T=5, d=3, **kw):
    ag = np.linspace(0, 1, (T + 1) * d, dtype=np.float32).reshape(T + 1, d)
    args = dict(
        task="FetchPush-v4", worker_id="w0", seq=7, achieved_goals=ag, desired_goal=ag[-1], success=True, length=T
    )
    args.update(kw)
    return m.EpisodeMsg(**args)


def raw_episode(**override):
    d = msgpack.unpackb(codec.encode(episode()), raw=False)
    for k, v in override.items():
        if v is _DEL:
            d.pop(k)
        else:
            d[k] = v
    return msgpack.packb(d, use_bin_type=True)


_DEL = object()


# ---------------------------------------------------------------- round trips
def test_episode_round_trip():
    e = episode(info={"epoch": 3, "note": "x"}, stream="ab12")
    out = codec.decode_episode(codec.encode(e))
    assert (out.task, out.worker_id, out.seq, out.success, out.length, out.stream) == (
        "FetchPush-v4",
        "w0",
        7,
        True,
        5,
        "ab12",
    )
    np.testing.assert_array_equal(out.achieved_goals, e.achieved_goals)
    np.testing.assert_array_equal(out.desired_goal, e.desired_goal)
    assert out.info == {"epoch": 3, "note": "x"}
    assert out.v == PROTOCOL_VERSION


def test_request_reply_error_status_round_trips():
    r = m.SubgoalRequest(task="FetchPush-v4", start=np.zeros(3), goal=np.ones(3), k=4)
    out = codec.decode_subgoal_request(codec.encode(r))
    assert out.k == 4 and out.start.dtype == np.float32 and out.goal.tolist() == [1, 1, 1]
    assert codec.decode_subgoal_request(codec.encode(m.SubgoalRequest("T", np.zeros(2), np.zeros(2)))).k is None
    rep = m.SubgoalReply(
        ready=True, subgoals=np.arange(12, dtype=np.float32).reshape(4, 3), model_version=9, train_steps=12, k=4
    )
    out = codec.decode_reply(codec.encode(rep))
    assert isinstance(out, m.SubgoalReply) and out.ready and out.model_version == 9 and out.train_steps == 12
    np.testing.assert_array_equal(out.subgoals, rep.subgoals)
    err = codec.decode_reply(codec.encode(m.ErrorReply(code="bad_shape", message="nope")))
    assert isinstance(err, m.ErrorReply) and err.code == "bad_shape"
    st = m.StatusReply(tasks={"T": {"episodes_received": 3}}, workers=["T/w0"], uptime_s=1.5)
    assert codec.decode_status(codec.encode(st)).to_dict() == st.to_dict()
    rr = codec.decode_replay_request(codec.encode(m.ReplayRequest(from_seq=5, max_count=10, stream="s")))
    assert (rr.from_seq, rr.max_count, rr.stream) == (5, 10, "s")


def test_a_request_may_state_its_deadline_and_a_bad_one_is_refused():
    r = m.SubgoalRequest(task="FetchPush-v4", start=np.zeros(3), goal=np.ones(3), deadline_ms=50)
    assert codec.decode_subgoal_request(codec.encode(r)).deadline_ms == 50.0
    d = msgpack.unpackb(codec.encode(r), raw=False)
    for bad in (0, -5.0, float("nan"), float("inf"), True, "50"):
        d["deadline_ms"] = bad
        with pytest.raises(ProtocolError) as e:
            codec.decode_subgoal_request(msgpack.packb(d, use_bin_type=True))
        assert e.value.code == m.BAD_FIELD, bad


def test_float64_and_int_arrays_are_accepted_as_float32():
    d = msgpack.unpackb(codec.encode(m.SubgoalRequest("T", np.zeros(3), np.ones(3))), raw=False)
    d["start"] = codec.encode_array(np.array([1.0, 2.0, 3.0]), "<f8")
    d["goal"] = codec.encode_array(np.array([1, 2, 3]), "<i4")
    out = codec.decode_subgoal_request(msgpack.packb(d, use_bin_type=True))
    assert out.start.dtype == np.float32 and out.goal.tolist() == [1, 2, 3]


def test_unknown_fields_are_ignored():
    b = raw_episode(future_field={"a": 1}, another=[1, 2, 3])
    assert codec.decode_episode(b).seq == 7


# ---------------------------------------------------------------- one test per bad-input class
def code_of(fn, payload, **kw):
    with pytest.raises(ProtocolError) as ei:
        fn(payload, **kw)
    return ei.value.code


def test_not_msgpack():
    assert code_of(codec.decode_episode, b"\xc1garbage") == "not_msgpack"
    assert code_of(codec.decode_episode, b"") == "not_msgpack"
    assert code_of(codec.decode_episode, codec.encode(episode()) + b"\x00") == "not_msgpack"  # trailing bytes
    assert code_of(codec.decode_episode, msgpack.packb(msgpack.ExtType(1, b"x"))) == "not_msgpack"


def test_top_level_not_a_map():
    assert code_of(codec.decode_episode, msgpack.packb([1, 2, 3])) == "bad_field"


def test_bad_version():
    assert code_of(codec.decode_episode, raw_episode(v=2)) == "bad_version"
    assert code_of(codec.decode_episode, raw_episode(v=_DEL)) == "bad_version"
    assert code_of(codec.decode_episode, raw_episode(v="1")) == "bad_version"


def test_wrong_message_type():
    req = codec.encode(m.SubgoalRequest("T", np.zeros(3), np.ones(3)))
    assert code_of(codec.decode_episode, req) == "bad_type"


def test_missing_and_wrongly_typed_fields():
    for field in ("task", "worker_id", "seq", "achieved_goals", "desired_goal", "success", "length"):
        assert code_of(codec.decode_episode, raw_episode(**{field: _DEL})) == "bad_field", field
    assert code_of(codec.decode_episode, raw_episode(seq="7")) == "bad_field"
    assert code_of(codec.decode_episode, raw_episode(seq=True)) == "bad_field"
    assert code_of(codec.decode_episode, raw_episode(seq=-1)) == "bad_field"
    assert code_of(codec.decode_episode, raw_episode(success=1)) == "bad_field"
    assert code_of(codec.decode_episode, raw_episode(task="a/b")) == "bad_field"
    assert code_of(codec.decode_episode, raw_episode(worker_id="*")) == "bad_field"
    assert code_of(codec.decode_episode, raw_episode(length=4)) == "bad_field"
    assert code_of(codec.decode_episode, raw_episode(achieved_goals=[1, 2])) == "bad_field"
    assert code_of(codec.decode_episode, raw_episode(info={"a": [1]})) == "bad_field"


def test_wrong_shapes_and_dtypes():
    ag = codec.encode_array(np.zeros((6, 3)))
    bad = dict(ag, shape=[6, 4])
    assert code_of(codec.decode_episode, raw_episode(achieved_goals=bad)) == "bad_shape"
    assert code_of(codec.decode_episode, raw_episode(achieved_goals=codec.encode_array(np.zeros(18)))) == "bad_shape"
    assert code_of(codec.decode_episode, raw_episode(desired_goal=codec.encode_array(np.zeros(4)))) == "bad_shape"
    assert code_of(codec.decode_episode, raw_episode(achieved_goals=dict(ag, dtype="|O"))) == "bad_dtype"
    assert code_of(codec.decode_episode, raw_episode(achieved_goals=dict(ag, shape=[-6, 3]))) == "bad_shape"
    req = msgpack.unpackb(codec.encode(m.SubgoalRequest("T", np.zeros(3), np.ones(3))), raw=False)
    req["goal"] = codec.encode_array(np.zeros(2))
    assert code_of(codec.decode_subgoal_request, msgpack.packb(req, use_bin_type=True)) == "bad_shape"


def test_non_finite():
    ag = np.zeros((6, 3), np.float32)
    ag[2, 1] = np.nan
    assert code_of(codec.decode_episode, codec.encode(episode(achieved_goals=ag))) == "non_finite"
    assert code_of(codec.decode_episode, raw_episode(desired_goal=codec.encode_array([0, np.inf, 0]))) == "non_finite"
    big = codec.encode_array(np.full(3, 1e300), "<f8")  # overflows float32
    assert code_of(codec.decode_episode, raw_episode(desired_goal=big)) == "non_finite"


def test_empty_episode():
    assert (
        code_of(codec.decode_episode, codec.encode(episode(achieved_goals=np.zeros((1, 3)), length=0)))
        == "empty_episode"
    )
    assert (
        code_of(codec.decode_episode, codec.encode(episode(achieved_goals=np.zeros((0, 3)), length=-1)))
        == "empty_episode"
    )


def test_oversized_payload_checked_before_decoding():
    data = codec.encode(episode(T=2000))
    assert code_of(codec.decode_episode, data, max_payload_bytes=1000) == "too_large"
    # even garbage is refused by size first
    assert code_of(codec.decode_episode, b"\xc1" * 5000, max_payload_bytes=1000) == "too_large"


def test_bad_k():
    req = msgpack.unpackb(codec.encode(m.SubgoalRequest("T", np.zeros(3), np.ones(3))), raw=False)
    req["k"] = 0
    assert code_of(codec.decode_subgoal_request, msgpack.packb(req, use_bin_type=True)) == "bad_k"
    req["k"] = "4"
    assert code_of(codec.decode_subgoal_request, msgpack.packb(req, use_bin_type=True)) == "bad_field"


# ---------------------------------------------------------------- keys
def test_keys():
    assert keys.episodes_key("hp", "FetchPush-v4") == "hp/FetchPush-v4/episodes"
    assert keys.subgoals_key("hp", "FetchPush-v4") == "hp/FetchPush-v4/subgoals"
    assert keys.status_key("hp") == "hp/status"
    assert keys.worker_presence_key("hp", "T", "w1") == "hp/T/workers/w1"
    assert keys.worker_presence_pattern("hp") == "hp/*/workers/*"
    assert keys.all_episodes_key("x/y") == "x/y/*/episodes"
    assert keys.parse_task("hp", "hp/FetchPush-v4/episodes") == "FetchPush-v4"
    assert keys.parse_presence("hp", "hp/T/workers/w1") == ("T", "w1")
    for bad in ("", "a/b", "a*", "$x", "a#", "q?", "@a"):
        with pytest.raises(ValueError):
            keys.episodes_key("hp", bad)
        with pytest.raises(ValueError):
            keys.worker_presence_key("hp", "T", bad)
    with pytest.raises(ValueError):
        keys.status_key("hp/")


def test_names_come_from_one_safe_alphabet():
    for good in ("FetchPush-v4", "gymnasium_robotics:FetchPush-v4", "vm-l0", "worker-0", "_x", "a" * 128, "3f9a.b"):
        assert keys.check_chunk(good) == good
    # `..` would put a task's checkpoint in the parent directory; NUL breaks every checkpoint; the others
    # are control or bidi characters that go raw into logs, or too long, or not ASCII
    for bad in ("..", ".", ".hidden", "-rf", "a\x00b", "a\u202eb", "a\nb", "x" * 129, "caf\u00e9", "a b", "a\\b"):
        with pytest.raises(ValueError, match="not a legal name"):
            keys.check_chunk(bad)
        assert code_of(codec.decode_episode, raw_episode(task=bad)) == "bad_field"
        assert code_of(codec.decode_episode, raw_episode(stream=bad)) == "bad_field"
    assert keys.parse_task("hp", "hp/../episodes") is None and keys.parse_task("hp", "hp/**") is None
    assert keys.parse_task("hp", "hp/*/episodes") is None and keys.parse_presence("hp", "hp/T/workers/a\x00") is None
    assert keys.is_concrete("hp/FetchPush-v4/subgoals") and not keys.is_concrete("hp/**")
    for text, name in (
        ("vm-l0", "vm-l0"),
        ("my host/42", "my_host_42"),
        ("..", "_.."),
        ("", "_"),
        ("é" * 200, "_" * 128),
    ):
        assert keys.as_name(text) == name and keys.is_name(name)
    assert not keys.is_concrete("hp/Fetch$*/subgoals")


def test_seq_is_bounded_so_gap_counts_cannot_overflow():
    assert codec.decode_episode(raw_episode(seq=2**53 - 1)).seq == 2**53 - 1
    assert code_of(codec.decode_episode, raw_episode(seq=2**53)) == "bad_field"
    assert code_of(codec.decode_episode, raw_episode(seq=2**64 - 1)) == "bad_field"
    big = codec.encode(m.ReplayRequest(from_seq=0, max_count=1))
    d = msgpack.unpackb(big)
    d["from_seq"] = 2**63
    assert code_of(codec.decode_replay_request, msgpack.packb(d)) == "bad_field"


# ---------------------------------------------------------------- the document's bytes are exact
def _hex_blocks(text: str, name: str) -> bytes:
    mt = re.search(rf"<!-- hex:{name} -->\s*```\n(.*?)```", text, re.S)
    assert mt, f"no hex block {name} in PROTOCOL.md"
    return bytes.fromhex("".join(mt.group(1).split()))


def test_protocol_md_worked_example_decodes():
    text = (ROOT / "PROTOCOL.md").read_text()
    req = codec.decode_subgoal_request(_hex_blocks(text, "request"))
    assert req.task == "FetchPush-v4" and req.k == 4
    np.testing.assert_allclose(req.start, [1.3, 0.75, 0.425], rtol=1e-6)
    rep = codec.decode_reply(_hex_blocks(text, "reply"))
    assert isinstance(rep, m.SubgoalReply) and rep.ready and rep.subgoals.shape == (4, 3)
    err = codec.decode_reply(_hex_blocks(text, "error"))
    assert isinstance(err, m.ErrorReply) and err.code == "unknown_task"
    ep = codec.decode_episode(_hex_blocks(text, "episode"))
    assert ep.length == 2 and ep.achieved_goals.shape == (3, 3)
    for code in m.ERROR_CODES:
        assert f"`{code}`" in text, code
