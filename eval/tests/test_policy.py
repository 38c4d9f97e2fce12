"""ONNX export of SB3 actors (deterministic mean, tanh-squashed, rescaled) and ONNX rollouts."""

from __future__ import annotations

import numpy as np
import pytest

from eval import dataset as ds
from eval.envs import make_env
from eval.policy import OnnxPolicy, export_sb3
from eval.rollout import rollout


@pytest.fixture(scope="module")
def sac_hopper(tmp_path_factory):
    import torch
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", make_env("Hopper-v5"), seed=3, device="cpu", learning_starts=0)
    # Move the weights off their initialisation so the mean and log_std heads matter.
    rng = np.random.default_rng(0)
    for p in model.policy.actor.parameters():
        p.data.add_(torch.as_tensor(0.3 * rng.standard_normal(tuple(p.shape)), dtype=torch.float32))
    path = export_sb3(model, tmp_path_factory.mktemp("onnx") / "hopper-sac.onnx", {"role": "test"})
    return model, path


def test_sac_export_matches_sb3_predict(sac_hopper):
    model, path = sac_hopper
    pol = OnnxPolicy(path)
    obs = np.random.default_rng(1).standard_normal((256, 11)).astype(np.float32) * 3
    ref = model.predict(obs, deterministic=True)[0]
    # The bound train_expert's export check uses: float32 kernels differ by CPU (torch against
    # ONNX Runtime, 1.1e-5 at most on an AMD machine whose numpy stops at AVX2; under 1e-5 before).
    np.testing.assert_allclose(pol(obs), ref, atol=1e-4)
    assert pol.metadata["role"] == "test" and pol.metadata["algo"] == "SAC"
    assert pol.stochastic_capable


def test_sac_stochastic_sample_matches_sb3_distribution(sac_hopper):
    import torch

    model, path = sac_hopper
    pol = OnnxPolicy(path)
    obs = np.random.default_rng(2).standard_normal((8, 11)).astype(np.float32)
    eps = np.random.default_rng(3).standard_normal((8, 3)).astype(np.float32)
    a = pol.act(obs, eps)
    with torch.no_grad():
        mean, log_std, _ = model.policy.actor.get_action_dist_params(torch.as_tensor(obs))
        sample = torch.tanh(mean + log_std.exp() * torch.as_tensor(eps)).numpy()
    np.testing.assert_allclose(a, model.policy.unscale_action(sample), atol=1e-5)
    assert np.all(a >= -1) and np.all(a <= 1)


def test_td3_export_rescales_to_action_bounds(tmp_path):
    from stable_baselines3 import TD3

    model = TD3("MlpPolicy", make_env("Pendulum-v1"), seed=0, device="cpu")
    pol = OnnxPolicy(export_sb3(model, tmp_path / "p.onnx"))
    obs = np.random.default_rng(0).standard_normal((64, 3)).astype(np.float32)
    np.testing.assert_allclose(pol(obs), model.predict(obs, deterministic=True)[0], atol=1e-5)
    big = pol.act(obs, np.full((64, 1), 50.0, np.float32), noise=0.1)
    assert np.all(np.abs(big) <= 2.0) and np.abs(big).max() == pytest.approx(2.0)


def test_onnx_rollout_is_deterministic(sac_hopper, tmp_path):
    _, path = sac_hopper
    runs = [rollout("Hopper-v5", OnnxPolicy(path), seed=5, stream=2, transitions=300, slots=4) for _ in range(2)]
    for r in runs:
        ds.validate(r)
        assert len(r) == 300
    sums = [ds.sha256(ds.write(r, tmp_path / f"r{i}.parquet")) for i, r in enumerate(runs)]
    assert sums[0] == sums[1]
    other = rollout("Hopper-v5", OnnxPolicy(path), seed=6, stream=2, transitions=300, slots=4)
    assert not np.array_equal(other.observations, runs[0].observations)


def test_mujoco_datasets_from_onnx_policies(sac_hopper, tmp_path, monkeypatch):
    """make_datasets on a MuJoCo task: ONNX policies in, D4RL layout out, terminals where Hopper falls."""
    from eval import make_datasets

    _, path = sac_hopper
    monkeypatch.setattr(make_datasets, "policy_path", lambda env_id, role: path)
    p = make_datasets.ensure("Hopper-v5", 400, 0, out_dir=tmp_path, checksums=tmp_path / "s.sha256")
    t, e = ds.read(p.dataset), ds.read(p.expert)
    ds.validate(t)
    ds.validate(e)
    assert len(t) == 800 and t.observations.shape[1] == 11 and t.actions.shape[1] == 3
    assert t.terminals.any()  # this random-weight policy falls: a real terminal, not a timeout
    assert not (t.terminals & t.timeouts).any()
    assert len(np.unique(e.episode_id)) == 10
    import pyarrow.parquet as pq

    meta = pq.read_schema(p.dataset).metadata
    assert meta[b"sapa.eval.policies"].decode().startswith("medium:")
