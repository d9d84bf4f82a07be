"""msgpack encode/decode with strict validation. No pickle, no msgpack-numpy.

Arrays travel as ``{"dtype": "<f4", "shape": [..], "data": <bin>}`` with a dtype whitelist.
Every decode_* raises ``ProtocolError(code, message)`` on bad input; sizes are checked before decoding.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from protocol import PROTOCOL_VERSION
from protocol import messages as m
from protocol.keys import check_chunk
from protocol.messages import ProtocolError

DEFAULT_MAX_PAYLOAD_BYTES = 1 << 20  # 1 MiB; Zenoh drops larger messages silently, so we refuse them first
MAX_ARRAY_LEN = 64
MAX_MAP_LEN = 64
MAX_STR_LEN = 256
MAX_K = 32
MAX_GOAL_DIM = 64
MAX_EPISODE_STEPS = 100_000
MAX_SEQ = 2**53 - 1  # exact in a float64, so a controller in any language can count to it
DTYPE_WHITELIST = {"<f4": np.float32, "<f8": np.float64, "<f2": np.float16, "<i4": np.int32, "<i8": np.int64}


def _ext_hook(code, data):
    raise ProtocolError(m.NOT_MSGPACK, f"msgpack extension types are not allowed (ext {code})")


def _unpack(payload: bytes, max_payload_bytes: int) -> dict:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError(m.NOT_MSGPACK, f"payload must be bytes, got {type(payload).__name__}")
    n = len(payload)
    if n > max_payload_bytes:
        raise ProtocolError(m.TOO_LARGE, f"payload of {n} bytes exceeds the limit of {max_payload_bytes} bytes")
    if n == 0:
        raise ProtocolError(m.NOT_MSGPACK, "empty payload")
    try:
        obj = msgpack.unpackb(
            bytes(payload),
            raw=False,
            strict_map_key=True,
            ext_hook=_ext_hook,
            max_bin_len=max_payload_bytes,
            max_str_len=MAX_STR_LEN * 64,
            max_array_len=MAX_ARRAY_LEN * 16,
            max_map_len=MAX_MAP_LEN * 16,
        )
    except ProtocolError:
        raise
    except Exception as e:  # ExtraData, FormatError, ValueError, UnicodeDecodeError, ...
        raise ProtocolError(m.NOT_MSGPACK, f"not a msgpack document: {type(e).__name__}: {e}") from None
    if not isinstance(obj, dict):
        raise ProtocolError(m.BAD_FIELD, f"top level must be a map, got {type(obj).__name__}")
    v = obj.get("v")
    if not isinstance(v, int) or isinstance(v, bool):
        raise ProtocolError(m.BAD_VERSION, f"missing or non-integer protocol version 'v': {v!r}")
    if v != PROTOCOL_VERSION:
        raise ProtocolError(m.BAD_VERSION, f"protocol version {v} not supported (this side speaks {PROTOCOL_VERSION})")
    return obj


def _expect_type(obj: dict, tag: str) -> None:
    t = obj.get("type")
    if t != tag:
        raise ProtocolError(m.BAD_TYPE, f"expected message type {tag!r}, got {t!r}")


def _get(obj: dict, name: str, types, *, required: bool = True, default=None):
    if name not in obj:
        if required:
            raise ProtocolError(m.BAD_FIELD, f"missing field {name!r}")
        return default
    val = obj[name]
    if val is None and not required:
        return default
    if types is int and (isinstance(val, bool) or not isinstance(val, int)):
        raise ProtocolError(m.BAD_FIELD, f"field {name!r} must be an integer, got {type(val).__name__}")
    if not isinstance(val, types):
        raise ProtocolError(m.BAD_FIELD, f"field {name!r} has wrong type {type(val).__name__}")
    return val


def _get_str(obj: dict, name: str, *, required: bool = True, default: str = "", chunk: bool = False) -> str:
    """A string field; `chunk`: a name (keys.NAME_ALPHABET), which may be empty only if it is optional."""
    s = _get(obj, name, str, required=required, default=default)
    if len(s) > MAX_STR_LEN:
        raise ProtocolError(m.BAD_FIELD, f"field {name!r} longer than {MAX_STR_LEN} characters")
    if chunk and (s or required):
        try:
            check_chunk(s, name)
        except ValueError as e:
            raise ProtocolError(m.BAD_FIELD, str(e)) from None
    return s


def encode_array(a: np.ndarray, dtype: str = "<f4") -> dict:
    arr = np.ascontiguousarray(np.asarray(a), dtype=np.dtype(dtype))
    return {"dtype": dtype, "shape": list(arr.shape), "data": arr.tobytes()}


def decode_array(val: Any, name: str, *, ndim: int, finite: bool = True) -> np.ndarray:
    """Decode an array field to float32 with ``ndim`` dimensions; raise ProtocolError on anything else."""
    if not isinstance(val, dict):
        raise ProtocolError(m.BAD_FIELD, f"field {name!r} must be an array map {{dtype, shape, data}}")
    dt = val.get("dtype")
    if dt not in DTYPE_WHITELIST:
        raise ProtocolError(m.BAD_DTYPE, f"field {name!r}: dtype {dt!r} not in {sorted(DTYPE_WHITELIST)}")
    shape = val.get("shape")
    if not isinstance(shape, list) or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in shape):
        raise ProtocolError(m.BAD_SHAPE, f"field {name!r}: shape must be a list of non-negative integers")
    if len(shape) != ndim:
        raise ProtocolError(m.BAD_SHAPE, f"field {name!r}: expected {ndim} dimension(s), got shape {shape}")
    data = val.get("data")
    if not isinstance(data, (bytes, bytearray)):
        raise ProtocolError(m.BAD_FIELD, f"field {name!r}: data must be bin")
    np_dt = np.dtype(DTYPE_WHITELIST[dt])
    n = math.prod(shape)
    if n * np_dt.itemsize != len(data):
        raise ProtocolError(
            m.BAD_SHAPE, f"field {name!r}: shape {shape} x {np_dt.itemsize} bytes != {len(data)} bytes of data"
        )
    with np.errstate(over="ignore", invalid="ignore"):
        arr = np.frombuffer(data, dtype=np_dt).reshape(shape).astype(np.float32)
    if finite and not np.isfinite(arr).all():
        raise ProtocolError(m.NON_FINITE, f"field {name!r} contains NaN or inf (or overflows float32)")
    return arr


def _pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


# ---------------------------------------------------------------- encode
def encode(msg) -> bytes:
    if isinstance(msg, m.EpisodeMsg):
        d = {
            "v": msg.v,
            "type": m.T_EPISODE,
            "task": msg.task,
            "worker_id": msg.worker_id,
            "seq": int(msg.seq),
            "achieved_goals": encode_array(msg.achieved_goals),
            "desired_goal": encode_array(msg.desired_goal),
            "success": bool(msg.success),
            "length": int(msg.length),
        }
        if msg.stream:
            d["stream"] = msg.stream
        if msg.info:
            d["info"] = dict(msg.info)
        return _pack(d)
    if isinstance(msg, m.SubgoalRequest):
        d = {
            "v": msg.v,
            "type": m.T_SUBGOAL_REQUEST,
            "task": msg.task,
            "start": encode_array(msg.start),
            "goal": encode_array(msg.goal),
        }
        if msg.k is not None:
            d["k"] = int(msg.k)
        if msg.deadline_ms is not None:
            d["deadline_ms"] = float(msg.deadline_ms)
        return _pack(d)
    if isinstance(msg, m.SubgoalReply):
        return _pack(
            {
                "v": msg.v,
                "type": m.T_SUBGOAL_REPLY,
                "ready": bool(msg.ready),
                "subgoals": encode_array(msg.subgoals),
                "model_version": int(msg.model_version),
                "train_steps": int(msg.train_steps),
                "k": int(msg.k),
            }
        )
    if isinstance(msg, m.ErrorReply):
        return _pack({"v": msg.v, "type": m.T_ERROR, "code": msg.code, "message": msg.message})
    if isinstance(msg, m.StatusReply):
        d = msg.to_dict()
        d["type"] = m.T_STATUS
        return _pack(d)
    if isinstance(msg, m.ReplayRequest):
        return _pack(
            {
                "v": msg.v,
                "type": m.T_REPLAY_REQUEST,
                "from_seq": int(msg.from_seq),
                "max_count": int(msg.max_count),
                "stream": msg.stream,
            }
        )
    raise TypeError(f"cannot encode {type(msg).__name__}")


# ---------------------------------------------------------------- decode
def decode_episode(payload: bytes, *, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES) -> m.EpisodeMsg:
    obj = _unpack(payload, max_payload_bytes)
    _expect_type(obj, m.T_EPISODE)
    task = _get_str(obj, "task", chunk=True)
    worker_id = _get_str(obj, "worker_id", chunk=True)
    stream = _get_str(obj, "stream", required=False, default="", chunk=True)
    seq = _get_seq(obj, "seq")
    success = _get(obj, "success", bool)
    length = _get(obj, "length", int)
    ag = decode_array(
        obj.get("achieved_goals") if "achieved_goals" in obj else _missing("achieved_goals"), "achieved_goals", ndim=2
    )
    dg = decode_array(
        obj.get("desired_goal") if "desired_goal" in obj else _missing("desired_goal"), "desired_goal", ndim=1
    )
    if ag.shape[0] < 2:
        raise ProtocolError(m.EMPTY_EPISODE, f"an episode needs at least 2 achieved goals (T >= 1), got {ag.shape[0]}")
    if ag.shape[0] - 1 > MAX_EPISODE_STEPS:
        raise ProtocolError(m.TOO_LARGE, f"episode longer than {MAX_EPISODE_STEPS} steps")
    d = ag.shape[1]
    if not 1 <= d <= MAX_GOAL_DIM:
        raise ProtocolError(m.BAD_SHAPE, f"goal size must be in 1..{MAX_GOAL_DIM}, got {d}")
    if dg.shape != (d,):
        raise ProtocolError(m.BAD_SHAPE, f"desired_goal shape {dg.shape} does not match achieved_goals goal size {d}")
    if length != ag.shape[0] - 1:
        raise ProtocolError(m.BAD_FIELD, f"length {length} != len(achieved_goals) - 1 = {ag.shape[0] - 1}")
    info = _get(obj, "info", dict, required=False, default={})
    for kk, vv in info.items():
        if not isinstance(kk, str) or not isinstance(vv, (str, int, float, bool)):
            raise ProtocolError(m.BAD_FIELD, "info must map strings to scalars (str, int, float, bool)")
    return m.EpisodeMsg(
        task=task,
        worker_id=worker_id,
        seq=seq,
        achieved_goals=ag,
        desired_goal=dg,
        success=success,
        length=length,
        stream=stream,
        info=dict(info),
    )


def _get_seq(obj: dict, name: str) -> int:
    seq = _get(obj, name, int)
    if not 0 <= seq <= MAX_SEQ:
        raise ProtocolError(m.BAD_FIELD, f"{name} must be in 0..2^53-1, got {seq}")
    return seq


def _missing(name):
    raise ProtocolError(m.BAD_FIELD, f"missing field {name!r}")


def decode_subgoal_request(payload: bytes, *, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES) -> m.SubgoalRequest:
    obj = _unpack(payload, max_payload_bytes)
    _expect_type(obj, m.T_SUBGOAL_REQUEST)
    task = _get_str(obj, "task", chunk=True)
    start = decode_array(obj["start"] if "start" in obj else _missing("start"), "start", ndim=1)
    goal = decode_array(obj["goal"] if "goal" in obj else _missing("goal"), "goal", ndim=1)
    if start.shape != goal.shape:
        raise ProtocolError(m.BAD_SHAPE, f"start {start.shape} and goal {goal.shape} differ in size")
    if not 1 <= start.shape[0] <= MAX_GOAL_DIM:
        raise ProtocolError(m.BAD_SHAPE, f"goal size must be in 1..{MAX_GOAL_DIM}")
    k = _get(obj, "k", int, required=False, default=None)
    if k is not None and not 1 <= k <= MAX_K:
        raise ProtocolError(m.BAD_K, f"k must be in 1..{MAX_K}, got {k}")
    deadline = _get(obj, "deadline_ms", (int, float), required=False, default=None)
    if deadline is not None and (isinstance(deadline, bool) or not (math.isfinite(deadline) and deadline > 0)):
        raise ProtocolError(m.BAD_FIELD, f"deadline_ms must be a positive number of ms, got {deadline!r}")
    return m.SubgoalRequest(
        task=task, start=start, goal=goal, k=k, deadline_ms=None if deadline is None else float(deadline)
    )


def decode_reply(payload: bytes, *, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES):
    """Decode a reply to a subgoal query: a SubgoalReply or an ErrorReply."""
    obj = _unpack(payload, max_payload_bytes)
    t = obj.get("type")
    if t == m.T_ERROR:
        return m.ErrorReply(code=_get_str(obj, "code"), message=_get(obj, "message", str))
    _expect_type(obj, m.T_SUBGOAL_REPLY)
    sg = decode_array(obj["subgoals"] if "subgoals" in obj else _missing("subgoals"), "subgoals", ndim=2)
    return m.SubgoalReply(
        ready=_get(obj, "ready", bool),
        subgoals=sg,
        model_version=_get(obj, "model_version", int),
        train_steps=_get(obj, "train_steps", int),
        k=_get(obj, "k", int),
    )


decode_subgoal_reply = decode_reply


def decode_error(payload: bytes, *, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES) -> m.ErrorReply:
    obj = _unpack(payload, max_payload_bytes)
    _expect_type(obj, m.T_ERROR)
    return m.ErrorReply(code=_get_str(obj, "code"), message=_get(obj, "message", str))


def decode_status(payload: bytes, *, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES) -> m.StatusReply:
    # Status maps grow with the number of tasks/workers; allow larger containers here.
    if len(payload) > max_payload_bytes:
        raise ProtocolError(m.TOO_LARGE, "status payload too large")
    try:
        obj = msgpack.unpackb(bytes(payload), raw=False, ext_hook=_ext_hook, strict_map_key=True)
    except Exception as e:
        raise ProtocolError(m.NOT_MSGPACK, f"not a msgpack document: {e}") from None
    if not isinstance(obj, dict) or obj.get("v") != PROTOCOL_VERSION:
        raise ProtocolError(m.BAD_VERSION, f"bad status version {obj.get('v') if isinstance(obj, dict) else None!r}")
    if obj.get("type") == m.T_ERROR:
        raise ProtocolError(obj.get("code", m.INTERNAL), obj.get("message", ""))
    _expect_type(obj, m.T_STATUS)
    return m.StatusReply(
        tasks=_get(obj, "tasks", dict),
        workers=_get(obj, "workers", list),
        uptime_s=float(_get(obj, "uptime_s", (int, float))),
        invalid=_get(obj, "invalid", dict, required=False, default={}),
        memory=_get(obj, "memory", dict, required=False, default={}),
    )


def decode_replay_request(payload: bytes) -> m.ReplayRequest:
    obj = _unpack(payload, 4096)
    _expect_type(obj, m.T_REPLAY_REQUEST)
    max_count = _get(obj, "max_count", int)
    if not 0 <= max_count <= m.MAX_REPLAY_EPISODES:
        raise ProtocolError(m.BAD_FIELD, f"max_count must be in 0..{m.MAX_REPLAY_EPISODES}, got {max_count}")
    return m.ReplayRequest(
        from_seq=_get_seq(obj, "from_seq"),
        max_count=max_count,
        stream=_get_str(obj, "stream", required=False, default="", chunk=True),
    )


def error_bytes(code: str, message: str) -> bytes:
    return encode(m.ErrorReply(code=code, message=message[:1000]))
