"""A worker checkpoint is saved as one transaction: a crash at any moment of a save leaves either the
previous checkpoint or the new one, every file of it, never new weights beside an old replay and meta."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from agent_worker import checkpoint


def save(directory: Path, generation: int) -> None:
    checkpoint.save_checkpoint(
        directory,
        {"epoch": generation, "episodes": 10 * generation},
        {"w": torch.full((3,), float(generation))},
        {"optim_step": torch.tensor(generation)},
        {"obs": np.full((4, 2), generation, dtype=np.float32)},
    )


def generations(directory: Path) -> dict[str, int]:
    """Which save each file of the checkpoint comes from, as a reader (or a resuming worker) sees it."""
    return {
        "meta": checkpoint.load_meta(directory)["epoch"],
        "policy": int(checkpoint.load_policy(directory)["w"][0]),
        "training": int(checkpoint.load_training(directory)["optim_step"]),
        "replay": int(checkpoint.load_replay(directory)["obs"][0, 0]),
    }


def files(directory: Path) -> set[str]:
    return {p.name for p in directory.iterdir()}


CLEAN = {checkpoint.META_FILE, checkpoint.POLICY_FILE, checkpoint.TRAINING_FILE, checkpoint.REPLAY_FILE}


def test_a_save_overwrites_every_file_and_leaves_no_journal(tmp_path):
    save(tmp_path, 1)
    save(tmp_path, 2)
    assert generations(tmp_path) == dict.fromkeys(["meta", "policy", "training", "replay"], 2)
    assert files(tmp_path) == CLEAN


def test_a_save_killed_before_its_commit_leaves_the_previous_checkpoint_whole(tmp_path, monkeypatch):
    save(tmp_path, 1)

    def killed(*_args, **_kwargs):  # dies while writing the replay: weights and optimiser are written
        raise KeyboardInterrupt("killed mid-save")

    monkeypatch.setattr(checkpoint.np, "savez", killed)
    with pytest.raises(KeyboardInterrupt):
        save(tmp_path, 2)
    monkeypatch.undo()
    assert generations(tmp_path) == dict.fromkeys(["meta", "policy", "training", "replay"], 1)
    assert checkpoint.checkpoint_epoch(tmp_path) == 1
    checkpoint.finish_interrupted_save(tmp_path)  # what the worker does before it resumes
    assert files(tmp_path) == CLEAN  # the uncommitted files are gone
    assert generations(tmp_path) == dict.fromkeys(["meta", "policy", "training", "replay"], 1)


@pytest.mark.parametrize("first_save", [False, True])
def test_a_save_killed_after_its_commit_is_rolled_forward(tmp_path, monkeypatch, first_save):
    if not first_save:
        save(tmp_path, 1)
    real_replace = os.replace

    def replace(src, dst):  # dies after renaming the policy into place, before the others
        if Path(dst).name == checkpoint.TRAINING_FILE:
            raise KeyboardInterrupt("killed mid-rename")
        real_replace(src, dst)

    monkeypatch.setattr(checkpoint.os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        save(tmp_path, 2)
    monkeypatch.undo()
    assert checkpoint.COMMIT_FILE in files(tmp_path)
    assert (tmp_path / (checkpoint.TRAINING_FILE + checkpoint.STAGED_SUFFIX)).is_file()
    # Readers already see the committed save, and so does the launcher's epoch.
    assert checkpoint.has_checkpoint(tmp_path)
    assert checkpoint.checkpoint_epoch(tmp_path) == 2
    assert generations(tmp_path) == dict.fromkeys(["meta", "policy", "training", "replay"], 2)
    checkpoint.finish_interrupted_save(tmp_path)
    assert files(tmp_path) == CLEAN
    assert generations(tmp_path) == dict.fromkeys(["meta", "policy", "training", "replay"], 2)
    save(tmp_path, 3)  # and the next save goes on as usual
    assert generations(tmp_path) == dict.fromkeys(["meta", "policy", "training", "replay"], 3)
