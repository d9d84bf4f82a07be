"""Worker checkpoints: state_dicts via torch.save, loaded with weights_only=True; the replay
buffer as a plain .npz (allow_pickle=False). Every file is written to a temporary name, fsynced and
renamed (hp_common.atomic), so a crash mid-write never leaves a torn checkpoint."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from hp_common.atomic import atomic_write

POLICY_FILE = "policy.pt"
TRAINING_FILE = "training.pt"
REPLAY_FILE = "replay.npz"
META_FILE = "meta.json"


def save_checkpoint(
    directory: Path,
    meta: dict,
    policy_state: dict,
    training_state: dict | None = None,
    replay_state: dict[str, np.ndarray] | None = None,
) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    atomic_write(directory / POLICY_FILE, lambda p: torch.save(policy_state, p))
    if training_state is not None:
        atomic_write(directory / TRAINING_FILE, lambda p: torch.save(training_state, p))
    if replay_state is not None:
        def write_npz(p: Path) -> None:
            with open(p, "wb") as f:
                np.savez(f, **replay_state)
        atomic_write(directory / REPLAY_FILE, write_npz)
    # meta last: its presence says the files beside it are complete.
    atomic_write(directory / META_FILE, lambda p: p.write_text(json.dumps(meta, indent=2, default=str)))


def has_checkpoint(directory: Path) -> bool:
    return (directory / META_FILE).is_file() and (directory / POLICY_FILE).is_file()


def checkpoint_epoch(directory: Path) -> int:
    """The epoch a run in this checkpoint directory starts at: the checkpoint's, or 0 with none."""
    return int(load_meta(directory)["epoch"]) if has_checkpoint(directory) else 0


def load_meta(directory: Path) -> dict:
    return json.loads((directory / META_FILE).read_text())


def load_policy(directory: Path) -> dict:
    return torch.load(directory / POLICY_FILE, weights_only=True)


def load_training(directory: Path) -> dict | None:
    path = directory / TRAINING_FILE
    return torch.load(path, weights_only=True) if path.is_file() else None


def load_replay(directory: Path) -> dict[str, np.ndarray] | None:
    path = directory / REPLAY_FILE
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}
