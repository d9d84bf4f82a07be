"""The one real learning test kept in CI: vanilla DDPG+HER solves FetchReach-v4 within
5 short epochs (10 cycles each) with the reference hyperparameters."""
import pytest

from agent_worker.__main__ import run
from agent_worker.config import WorkerConfig


@pytest.mark.learning
@pytest.mark.timeout(900)
def test_fetchreach_reaches_90_percent_within_5_short_epochs(tmp_path):
    history = run(WorkerConfig(env="FetchReach-v4", epochs=5, cycles=10, seed=0, run_dir=tmp_path,
                               progress=False, tensorboard=False))
    curve = [m["test_success"] for m in history]
    assert len(curve) == 5
    assert max(curve) >= 0.9, f"test success per epoch: {curve}"
