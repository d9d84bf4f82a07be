"""Worker checkpoints: state_dicts via torch.save, loaded with weights_only=True; the replay
buffer as a plain .npz (allow_pickle=False).

A checkpoint is several files that must agree (weights, optimiser, replay, meta), so one save is
one transaction: every new file is first written in full beside the old ones as `<name>.next`
(hp_common.atomic: fsynced, renamed), then `commit.json` names them (the commit point), then each
is renamed over its old self. A crash before the commit leaves the old checkpoint whole; one after
it is rolled forward by `finish_interrupted_save` (the worker calls it before it resumes). Without
the journal a kill mid-save (a docker stop past its grace period, the OOM killer) would leave new
weights beside an old replay and meta, which resumes silently as neither run."""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from hp_common.atomic import atomic_write, fsync_dir, remove_stale_temp_files

# hp-worker's exit code when its checkpoint cannot be read: no restart can help (hp-run does not restart it).
EXIT_CORRUPT_CHECKPOINT = 4

POLICY_FILE = "policy.pt"
TRAINING_FILE = "training.pt"
REPLAY_FILE = "replay.npz"
META_FILE = "meta.json"
COMMIT_FILE = "commit.json"
STAGED_SUFFIX = ".next"


class CorruptCheckpoint(Exception):
    """A checkpoint file that cannot be read, or that does not hold what a checkpoint holds. `path` names it."""

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = path


@contextlib.contextmanager
def reading(path: Path) -> Iterator[None]:
    """Any error inside (a torn zip, invalid JSON, a missing field, tensors of the wrong shape) becomes a
    CorruptCheckpoint naming `path`."""
    try:
        yield
    except CorruptCheckpoint:
        raise
    except Exception as e:
        raise CorruptCheckpoint(path, f"{type(e).__name__}: {str(e)[:300]}") from e


class CheckpointMismatch(ValueError):
    """A readable checkpoint of another run (another env): a user error, not a corrupt file."""


def set_aside(directory: Path) -> Path:
    """Renames a checkpoint directory to `<name>.corrupt-<unix time>` beside it (kept for a look)."""
    dest = directory.with_name(f"{directory.name}.corrupt-{int(time.time())}")
    os.replace(directory, dest)
    return dest


def save_checkpoint(
    directory: Path,
    meta: dict,
    policy_state: dict,
    training_state: dict | None = None,
    replay_state: dict[str, np.ndarray] | None = None,
) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    finish_interrupted_save(directory)
    staged: list[str] = []

    def stage(name: str, write) -> None:
        atomic_write(directory / (name + STAGED_SUFFIX), write)
        staged.append(name)

    stage(POLICY_FILE, lambda p: torch.save(policy_state, p))
    if training_state is not None:
        stage(TRAINING_FILE, lambda p: torch.save(training_state, p))
    if replay_state is not None:

        def write_npz(p: Path) -> None:
            with open(p, "wb") as f:
                np.savez(f, **replay_state)

        stage(REPLAY_FILE, write_npz)
    stage(META_FILE, lambda p: p.write_text(json.dumps(meta, indent=2, default=str)))
    atomic_write(directory / COMMIT_FILE, lambda p: p.write_text(json.dumps(staged)))
    finish_interrupted_save(directory)


def finish_interrupted_save(directory: Path) -> None:
    """Completes a save that was committed but not fully renamed, and drops the staged files of one
    that never committed; a no-op after a clean save. Only the process that writes this checkpoint
    may call it, as it deletes staged files; readers (`load_*`) read the committed files wherever
    they are at that moment."""
    remove_stale_temp_files(directory)  # of a save killed mid-write (SIGKILL): never renamed, never read
    commit = directory / COMMIT_FILE
    if commit.is_file():
        for name in json.loads(commit.read_text()):
            staged = directory / (name + STAGED_SUFFIX)
            if staged.is_file():  # renamed already when the crash came after this file
                os.replace(staged, directory / name)
        fsync_dir(directory)
        commit.unlink()
    for leftover in directory.glob("*" + STAGED_SUFFIX):
        leftover.unlink()
    fsync_dir(directory)


def has_checkpoint(directory: Path) -> bool:
    return _committed(directory, META_FILE).is_file() and _committed(directory, POLICY_FILE).is_file()


def _committed(directory: Path, name: str) -> Path:
    """Where the last committed save's `name` is: its staged file while the save is being renamed into
    place (or a crash stopped it there), else the file itself."""
    staged = directory / (name + STAGED_SUFFIX)
    return staged if (directory / COMMIT_FILE).is_file() and staged.is_file() else directory / name


def checkpoint_epoch(directory: Path) -> int:
    """The epoch a run in this checkpoint directory starts at: the checkpoint's, or 0 with none."""
    return int(load_meta(directory)["epoch"]) if has_checkpoint(directory) else 0


def load_meta(directory: Path) -> dict:
    return _read_committed(directory, META_FILE, lambda p: json.loads(p.read_text()))


def load_policy(directory: Path) -> dict:
    # map_location: a checkpoint written on a GPU loads on a CPU-only machine (and the reverse: load_state copies
    # the CPU tensors into the learner's device).
    return _read_committed(directory, POLICY_FILE, lambda p: torch.load(p, weights_only=True, map_location="cpu"))


def load_training(directory: Path) -> dict | None:
    if not _committed(directory, TRAINING_FILE).is_file():
        return None
    return _read_committed(directory, TRAINING_FILE, lambda p: torch.load(p, weights_only=True, map_location="cpu"))


def load_replay(directory: Path) -> dict[str, np.ndarray] | None:
    if not _committed(directory, REPLAY_FILE).is_file():
        return None

    def read(path: Path) -> dict[str, np.ndarray]:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}

    return _read_committed(directory, REPLAY_FILE, read)


def _read_committed(directory: Path, name: str, read):
    """Reads the last committed save's `name`, also while (or after a crash while) that save is being
    renamed into place: a reader sees what the worker will resume from."""
    path = _committed(directory, name)
    with reading(path):
        try:
            return read(path)
        except FileNotFoundError:
            if path == directory / name:
                raise
    with reading(directory / name):  # the staged file was renamed into place meanwhile
        return read(directory / name)
