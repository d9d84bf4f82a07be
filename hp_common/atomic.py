"""Crash-safe file replacement, for the checkpoints of workers and planner alike.

`write(tmp)` fills a temporary file next to `path`; its data is fsynced before the rename and the
directory after it, so a crash (or a power cut) at any moment leaves the old file or the new one,
never a torn or empty one. A process killed mid-write (SIGKILL, the OOM killer) leaves its temporary
`.<name>.tmp.<pid>` behind: `remove_stale_temp_files`, which the checkpoint writers call before they save,
deletes those of processes that are gone.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

TEMP_MARK = ".tmp."


def atomic_write(path: Path, write: Callable[[Path], None]) -> Path:
    tmp = path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}")
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    fsync_dir(path.parent)
    return path


def fsync_dir(directory: Path) -> None:
    """Makes the renames and deletions in `directory` durable."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def remove_stale_temp_files(directory: Path) -> list[Path]:
    """Deletes the temporary files `atomic_write` left in `directory` when its process died mid-write: those
    of pids that no longer run. A checkpoint directory has one writer at a time, and a temporary file of a live
    pid (this process's own included: in a fresh container a restarted worker can have its predecessor's pid)
    is left alone; the next write of that name replaces it anyway. Returns what it deleted."""
    removed = []
    for tmp in directory.glob(f".*{TEMP_MARK}*"):
        pid = tmp.name.rpartition(TEMP_MARK)[2]
        if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed
