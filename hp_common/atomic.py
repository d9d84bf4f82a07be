"""Crash-safe file replacement, for the checkpoints of workers and planner alike.

`write(tmp)` fills a temporary file next to `path`; its data is fsynced before the rename and the
directory after it, so a crash (or a power cut) at any moment leaves the old file or the new one,
never a torn or empty one.
"""
from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path


def atomic_write(path: Path, write: Callable[[Path], None]) -> Path:
    tmp = path.with_name(f".{path.name}.tmp.{os.getpid()}")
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
