"""Every message type of the protocol, with its version. Pure data: see codec.py for the bytes."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol import PROTOCOL_VERSION

# Message "type" tags on the wire.
T_EPISODE = "episode"
T_SUBGOAL_REQUEST = "subgoal_request"
T_SUBGOAL_REPLY = "subgoal_reply"
T_ERROR = "error"
T_STATUS = "status"
T_REPLAY_REQUEST = "replay_request"


class ProtocolError(Exception):
    """A message that does not satisfy the contract. ``code`` is a stable string (see PROTOCOL.md)."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


# Stable error codes.
NOT_MSGPACK = "not_msgpack"
BAD_VERSION = "bad_version"
BAD_TYPE = "bad_type"
BAD_FIELD = "bad_field"
BAD_SHAPE = "bad_shape"
BAD_DTYPE = "bad_dtype"
NON_FINITE = "non_finite"
EMPTY_EPISODE = "empty_episode"
TOO_LARGE = "too_large"
UNKNOWN_TASK = "unknown_task"
GOAL_SIZE_MISMATCH = "goal_size_mismatch"
BAD_K = "bad_k"
OVERLOADED = "overloaded"
INTERNAL = "internal"
BAD_KEY = "bad_key"
IMPLAUSIBLE = "implausible"
TOO_MANY_TASKS = "too_many_tasks"
ERROR_CODES = (
    NOT_MSGPACK,
    BAD_VERSION,
    BAD_TYPE,
    BAD_FIELD,
    BAD_SHAPE,
    BAD_DTYPE,
    NON_FINITE,
    EMPTY_EPISODE,
    TOO_LARGE,
    UNKNOWN_TASK,
    GOAL_SIZE_MISMATCH,
    BAD_K,
    OVERLOADED,
    INTERNAL,
    BAD_KEY,
    TOO_MANY_TASKS,
    IMPLAUSIBLE,
)


@dataclass
class EpisodeMsg:
    """A finished episode, published by a worker on ``{prefix}/{task}/episodes``."""

    task: str
    worker_id: str
    seq: int
    achieved_goals: np.ndarray  # (T+1, goal_dim) float32
    desired_goal: np.ndarray  # (goal_dim,) float32
    success: bool
    length: int  # T
    stream: str = ""  # identifies one publisher incarnation; dedup key is (worker_id, stream, seq)
    info: dict[str, Any] = field(default_factory=dict)  # optional scalars (str/int/float/bool)
    v: int = PROTOCOL_VERSION


@dataclass
class SubgoalRequest:
    task: str
    start: np.ndarray  # (goal_dim,)
    goal: np.ndarray  # (goal_dim,)
    k: int | None = None
    # The caller's deadline in ms (it waits this long for an answer); the planner refuses (`overloaded`) a
    # query that waited in its queue so long that an answer would come too late.
    deadline_ms: float | None = None
    v: int = PROTOCOL_VERSION


@dataclass
class SubgoalReply:
    ready: bool
    subgoals: np.ndarray  # (k, goal_dim) float32, or (0, goal_dim) when not ready
    model_version: int
    train_steps: int
    k: int
    v: int = PROTOCOL_VERSION


@dataclass
class ErrorReply:
    code: str
    message: str
    v: int = PROTOCOL_VERSION


@dataclass
class StatusReply:
    tasks: dict[str, dict[str, Any]]
    workers: list[str]  # live workers as "task/worker_id"
    uptime_s: float
    invalid: dict[str, int] = field(default_factory=dict)  # rejected episodes whose task could not be read
    memory: dict[str, Any] = field(default_factory=dict)  # the planner process's: rss_mib, heap_trims, last_trim_ms
    v: int = PROTOCOL_VERSION

    def to_dict(self) -> dict[str, Any]:
        return {
            "v": self.v,
            "tasks": self.tasks,
            "workers": self.workers,
            "uptime_s": self.uptime_s,
            "invalid": self.invalid,
            "memory": self.memory,
        }


# A replay request asks for at most this many episodes, a worker answers with at most this many and the planner
# reads at most this many replies to one request: one request cannot make either side move a whole cache.
MAX_REPLAY_EPISODES = 2000


@dataclass
class ReplayRequest:
    """Service -> worker: resend the cached episodes with seq >= from_seq (at most max_count)."""

    from_seq: int
    max_count: int = 1000
    stream: str = ""  # the stream from_seq refers to; a worker whose stream differs resends all it holds
    v: int = PROTOCOL_VERSION
