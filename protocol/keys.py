"""Key-expression builders. Every key the system uses is built here, never spelled out elsewhere.

Layout: ``{prefix}/{task}/{channel}`` with channel one of ``episodes``, ``subgoals``,
``workers/{worker_id}`` (liveliness presence) and ``replay/{worker_id}`` (a worker's episode cache);
``{prefix}/status`` is the service-wide status queryable.
"""

from __future__ import annotations

import re

DEFAULT_PREFIX = "hp"
# Task, worker, stream and group names, and prefix chunks: ASCII letters, digits and `_ . : -`, starting with
# a letter, digit or `_`, at most 128 characters. So a name is one literal key chunk (no wildcard, no `@`
# verbatim chunk), a safe file name (never `.` or `..`), and prints as itself (no control or bidi characters).
NAME_MAX_CHARS = 128
NAME_ALPHABET = "ASCII letters, digits and _ . : - (first a letter, digit or _), at most 128 characters"
_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.:-]{0,127}")


def check_chunk(value: str, what: str = "key chunk") -> str:
    """Return ``value`` if it is a legal name (NAME_ALPHABET), else raise ValueError."""
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what} must be a non-empty string, got {value!r}")
    if not _NAME.fullmatch(value):
        shown = ascii(value[:40]) + ("..." if len(value) > 40 else "")
        raise ValueError(f"{what} {shown} is not a legal name: {NAME_ALPHABET}")
    return value


def is_name(value: object) -> bool:
    return isinstance(value, str) and _NAME.fullmatch(value) is not None


def as_name(text: str) -> str:
    """`text` made a legal name: other characters become `_`, cut to NAME_MAX_CHARS."""
    name = re.sub(r"[^A-Za-z0-9_.:-]", "_", text)[:NAME_MAX_CHARS] or "_"
    return name if _NAME.fullmatch(name) else ("_" + name)[:NAME_MAX_CHARS]


def is_concrete(key: str) -> bool:
    """Whether a key names one resource: no `*` / `**` wildcard and no `$*` sub-chunk wildcard."""
    return "*" not in str(key)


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
    """The task chunk of ``{prefix}/{task}/...``, or None if ``key`` does not have that shape or the chunk
    is not a legal name (a wildcard, say)."""
    head = check_prefix(prefix) + "/"
    key = str(key)
    if not key.startswith(head):
        return None
    rest = key[len(head) :].split("/")
    return rest[0] if len(rest) >= 2 and _NAME.fullmatch(rest[0]) else None


def parse_presence(prefix: str, key: str) -> tuple[str, str] | None:
    """(task, worker_id) of a presence key, or None."""
    head = check_prefix(prefix) + "/"
    key = str(key)
    if not key.startswith(head):
        return None
    rest = key[len(head) :].split("/")
    if len(rest) == 3 and rest[1] == "workers" and _NAME.fullmatch(rest[0]) and _NAME.fullmatch(rest[2]):
        return rest[0], rest[2]
    return None
