"""Save/restore a task's planner (and the service's per-stream seen-seq tracking). Safe formats only:
torch.save of tensors/primitive containers, loaded with ``weights_only=True``; written atomically."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import torch

from hp_common.atomic import atomic_write, remove_stale_temp_files

FILE_NAME = "planner.pt"


def task_dir(root: str | Path, task: str) -> Path:
    return Path(root) / task


def save(root: str | Path, task: str, state: dict) -> Path:
    d = task_dir(root, task)
    d.mkdir(parents=True, exist_ok=True)
    remove_stale_temp_files(d)  # of a planner killed mid-save
    return atomic_write(d / FILE_NAME, lambda tmp: torch.save(state, tmp))


def load(path: str | Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def set_aside(path: Path) -> Path:
    """Renames an unusable checkpoint to `<name>.unusable-<unix time>` beside it: kept for a look, no longer
    restored, and not overwritten by the task's next save."""
    dest = path.with_name(f"{path.name}.unusable-{int(time.time())}")
    os.replace(path, dest)
    return dest


def list_tasks(root: str | Path) -> list[str]:
    r = Path(root)
    if not r.is_dir():
        return []
    return sorted(p.name for p in r.iterdir() if (p / FILE_NAME).is_file())


def keep_snapshot(path: Path, train_steps: int) -> Path:
    """Copy a just-written checkpoint to <task>/snapshots/step-<N>.pt (figures over training)."""
    d = path.parent / "snapshots"
    d.mkdir(exist_ok=True)
    dest = d / f"step-{train_steps:09d}.pt"
    shutil.copyfile(path, dest)
    return dest


def list_snapshots(root: str | Path, task: str) -> list[Path]:
    return sorted((task_dir(root, task) / "snapshots").glob("step-*.pt"))
