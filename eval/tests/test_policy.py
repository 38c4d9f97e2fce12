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


def test_a_rollout_leaves_out_rejected_episodes_whatever_the_slots(sac_hopper):
    _, path = sac_hopper
    judged = []

    def odd_only(index, observations):
        judged.append(index)
        assert observations.ndim == 2 and observations.shape[1] == 11
        return index % 2 == 1

    runs = [rollout("Hopper-v5", OnnxPolicy(path), seed=5, stream=1, transitions=300, slots=slots, keep=odd_only)
            for slots in (1, 4)]
    for r in runs:
        ds.validate(r)
        assert len(r) == 300  # the rejected episodes count for nothing
    assert any(i % 2 == 0 for i in judged), "some episode was rejected"
    np.testing.assert_array_equal(runs[0].observations, runs[1].observations)
    np.testing.assert_array_equal(runs[0].episode_id, runs[1].episode_id)
    # The kept episodes are the odd ones of the unfiltered rollout, in order (ids renumbered).
    every = rollout("Hopper-v5", OnnxPolicy(path), seed=5, stream=1, transitions=2000, slots=4)
    odd = np.concatenate([every.observations[every.episode_id == i]
                          for i in np.unique(every.episode_id) if i % 2 == 1])
    np.testing.assert_array_equal(runs[0].observations, odd[:300])
    with pytest.raises(RuntimeError, match="rejected"):
        rollout("Hopper-v5", OnnxPolicy(path), seed=5, stream=1, episodes=2, slots=2,
                keep=lambda i, o: False, max_rejected=3)


def test_an_upright_medium_half_keeps_its_size_and_says_what_it_left_out(sac_hopper, tmp_path, monkeypatch):
    """make_datasets' upright recipe: the medium half's rejected episodes are replaced, the expert
    half is untouched, and the metadata names the recipe and counts what was left out."""
    import pyarrow.parquet as pq

    from eval import make_datasets

    _, path = sac_hopper
    monkeypatch.setattr(make_datasets, "policy_path", lambda env_id, role: path)
    plain = make_datasets.ensure("Hopper-v5", 400, 0, out_dir=tmp_path / "plain", checksums=tmp_path / "p.sha256")
    # Hopper never rolls onto its back (it ends first): stand in a test that rejects odd lengths.
    monkeypatch.setattr(make_datasets.ds, "on_its_back", lambda observations: len(observations) % 2 == 1)
    monkeypatch.setattr(make_datasets, "UPRIGHT_MEDIUM", {"Hopper-v5"})
    # The plain file in the upright recipe's place is made again, not reused.
    import shutil

    shutil.copytree(tmp_path / "plain", tmp_path / "up")
    upright = make_datasets.ensure("Hopper-v5", 400, 0, out_dir=tmp_path / "up", checksums=tmp_path / "u.sha256")
    t, before = ds.read(upright.dataset), ds.read(plain.dataset)
    ds.validate(t)
    assert len(t) == len(before) == 800
    medium = t.episode_id[:400]
    lengths = np.unique(medium, return_counts=True)[1]
    assert np.all(lengths[:-1] % 2 == 0), "every whole medium episode kept is of even length"
    meta = pq.read_schema(upright.dataset).metadata
    assert meta[b"sapa.eval.recipe"] == b"eval.make_datasets v1, medium upright"
    assert int(meta[b"sapa.eval.medium_on_its_back_left_out"]) > 0
    assert b"sapa.eval.medium_on_its_back_left_out" not in pq.read_schema(plain.dataset).metadata
    np.testing.assert_array_equal(t.observations[400:], before.observations[400:])  # the expert half
    assert ds.sha256(upright.expert) == ds.sha256(plain.expert)
