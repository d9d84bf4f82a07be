"""Key-expression builders. Every key the system uses is built here, never spelled out elsewhere.

Layout: ``{prefix}/{task}/{channel}`` with channel one of ``episodes``, ``subgoals``,
``workers/{worker_id}`` (liveliness presence) and ``replay/{worker_id}`` (a worker's episode cache);
``{prefix}/status`` is the service-wide status queryable.
"""

from __future__ import annotations

DEFAULT_PREFIX = "hp"
_ILLEGAL = set("/*$#?")


def check_chunk(value: str, what: str = "key chunk") -> str:
    """Return ``value`` if it is a legal single key-expression chunk, else raise ValueError."""
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what} must be a non-empty string, got {value!r}")
    bad = sorted(set(value) & _ILLEGAL)
    if bad:
        raise ValueError(f"{what} {value!r} contains illegal character(s) {''.join(bad)!r} (not allowed: / * $ # ?)")
    if value.startswith("@") or any(c.isspace() for c in value):
        raise ValueError(f"{what} {value!r} may not start with '@' or contain whitespace")
    return value


def check_prefix(prefix: str) -> str:
    """A prefix may hold several chunks (``a/b``) but no wildcards and no empty chunk."""
    if not isinstance(prefix, str) or not prefix:
        raise ValueError(f"prefix must be a non-empty string, got {prefix!r}")
    for chunk in prefix.split("/"):
        check_chunk(chunk, "prefix chunk")
    return prefix


def episodes_key(prefix: str, task: str) -> str:
    return f"{check_prefix(prefix)}/{check_chunk(task, 'task')}/episodes"


def subgoals_key(prefix: str, task: str) -> str:
    return f"{check_prefix(prefix)}/{check_chunk(task, 'task')}/subgoals"


def status_key(prefix: str) -> str:
    return f"{check_prefix(prefix)}/status"


def worker_presence_key(prefix: str, task: str, worker_id: str) -> str:
    return f"{check_prefix(prefix)}/{check_chunk(task, 'task')}/workers/{check_chunk(worker_id, 'worker id')}"


def worker_presence_pattern(prefix: str) -> str:
    return f"{check_prefix(prefix)}/*/workers/*"


def replay_key(prefix: str, task: str, worker_id: str) -> str:
    return f"{check_prefix(prefix)}/{check_chunk(task, 'task')}/replay/{check_chunk(worker_id, 'worker id')}"


def all_episodes_key(prefix: str) -> str:
    return f"{check_prefix(prefix)}/*/episodes"


def all_subgoals_key(prefix: str) -> str:
    return f"{check_prefix(prefix)}/*/subgoals"


def parse_task(prefix: str, key: str) -> str | None:
    """The task chunk of ``{prefix}/{task}/...``, or None if ``key`` does not have that shape."""
    head = check_prefix(prefix) + "/"
    key = str(key)
    if not key.startswith(head):
        return None
    rest = key[len(head):].split("/")
    return rest[0] if len(rest) >= 2 and rest[0] else None


def parse_presence(prefix: str, key: str) -> tuple[str, str] | None:
    """(task, worker_id) of a presence key, or None."""
    head = check_prefix(prefix) + "/"
    key = str(key)
    if not key.startswith(head):
        return None
    rest = key[len(head):].split("/")
    if len(rest) == 3 and rest[1] == "workers" and rest[0] and rest[2]:
        return rest[0], rest[2]
    return None
