"""export_policy: the policy with its normaliser folded in, as a torch.export program and as ONNX, acts as
load_policy's policy does."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from trained_checkpoints import train_worker

from hindsight_planner import export_policy, load_policy

pytestmark = pytest.mark.timeout(300)
TOLERANCE = 1e-5  # absolute, on actions in [-1, 1]: float32 rounding of other kernels, nothing more


def random_observations(n: int, obs_dim: int, goal_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """n observations and goals over many scales: inside the normaliser's range, and far outside the clips."""
    rng = np.random.default_rng(1)
    scale = np.geomspace(0.01, 1000.0, n)[:, None]
    return (
        (rng.standard_normal((n, obs_dim)) * scale).astype(np.float32),
        (rng.standard_normal((n, goal_dim)) * scale).astype(np.float32),
    )


def test_the_exported_programs_act_as_the_loaded_policy_on_1000_random_observations(tmp_path):
    import threading

    policy = load_policy(train_worker(tmp_path / "run"))
    threads = set(threading.enumerate())
    exported = export_policy(policy, tmp_path / "exported")
    # No thread left behind (the exporter's progress bars start tqdm's monitor): the planner's trainer process is
    # forked only from a process with one thread.
    assert set(threading.enumerate()) == threads
    obs, goals = random_observations(1000, policy.obs_dim, policy.goal_dim)
    expected = policy.act({"observation": obs, "desired_goal": goals})
    assert np.abs(expected).max() <= 1.0 and len(np.unique(expected.round(3), axis=0)) > 100

    program = torch.export.load(exported.torch_export).module()
    with torch.no_grad():
        got = program(torch.from_numpy(obs), torch.from_numpy(goals)).numpy()
        one = program(torch.from_numpy(obs[:1]), torch.from_numpy(goals[:1])).numpy()  # any batch size
    np.testing.assert_allclose(got, expected, rtol=0, atol=TOLERANCE)
    np.testing.assert_allclose(one, expected[:1], rtol=0, atol=TOLERANCE)

    ort = pytest.importorskip("onnxruntime", reason="onnxruntime does not install here")
    session = ort.InferenceSession(str(exported.onnx), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["observation", "goal"]
    onnx_actions = session.run(["action"], {"observation": obs, "goal": goals})[0]
    np.testing.assert_allclose(onnx_actions, expected, rtol=0, atol=TOLERANCE)
    # The normaliser is in the file: a policy whose normaliser differs acts otherwise on the same inputs.
    assert (
        np.abs(
            onnx_actions
            - policy.net.actor(torch.from_numpy(np.concatenate([obs, goals], 1)).clamp(-5, 5)).detach().numpy()
        ).max()
        > 1e-2
    )
