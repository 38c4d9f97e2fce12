"""sapa-filter against a trajectory-per-row file written by the real Hugging Face `datasets`
library, as the Decision Transformer gym replay sets are laid out, and read back by it.

Run in the lerobot venv, which has `datasets` 4.8.5 (LeRobot depends on it):
"$(scripts/install-producers.sh lerobot | tail -n 1)/bin/python" -m pytest tests/producers/test_trajectory_rows.py

`datasets.Dataset.from_dict({...}).to_parquet(path)` writes one row per episode: observations and
actions as list<list<float>> (float32 from numpy), rewards as list<float>, dones as list<bool>,
and a `huggingface` key-value entry with the features. Loading uses
`datasets.load_dataset("parquet", data_files=...)` offline, its cache in a temporary HF_HOME.
"""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import (
    BUDGET, assert_restored_exactly, assert_same_schema, env_vars, poison_args, restore_args, run_sapa,
)

pytestmark = pytest.mark.skipif(importlib.util.find_spec("datasets") is None, reason="datasets is not installed (scripts/install-producers.sh lerobot)")

LENGTHS = [200, 57, 120, 1, 90, 200, 33]


def pendulum_episodes(seed: int = 0):
    """Pendulum-v1 episodes under a noisy swing-up controller (gymnasium's own dynamics)."""
    import gymnasium as gym

    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(seed)
    episodes = []
    for e, length in enumerate(LENGTHS):
        obs, _ = env.reset(seed=seed * 1000 + e)
        o, a, r, d = [], [], [], []
        for t in range(length):
            action = np.clip(-2.0 * obs[1] - 0.5 * obs[2] + rng.normal(0, 0.5), -2.0, 2.0)
            nxt, reward, terminated, truncated, _ = env.step(np.array([action], np.float32))
            o.append(obs.astype(np.float32).tolist())
            a.append([float(np.float32(action))])
            r.append(float(reward))
            d.append(t + 1 == length)
            obs = nxt
        episodes.append((o, a, r, d))
    return episodes


def write_with_datasets(path, episodes):
    import datasets

    data = {
        "observations": [e[0] for e in episodes],
        "actions": [e[1] for e in episodes],
        "rewards": [e[2] for e in episodes],
        "dones": [e[3] for e in episodes],
    }
    features = datasets.Features({
        "observations": datasets.Sequence(datasets.Sequence(datasets.Value("float32"))),
        "actions": datasets.Sequence(datasets.Sequence(datasets.Value("float32"))),
        "rewards": datasets.Sequence(datasets.Value("float32")),
        "dones": datasets.Sequence(datasets.Value("bool")),
    })
    datasets.Dataset.from_dict(data, features=features).to_parquet(str(path))


def load_with_datasets(path, hf_home):
    import datasets

    return datasets.load_dataset("parquet", data_files=str(path), split="train", cache_dir=str(hf_home / "cache"))


@pytest.fixture(autouse=True)
def offline(tmp_path):
    """Every `datasets` call offline, its caches under the test's directory (set before the
    first import: datasets reads them then)."""
    with env_vars(HF_HOME=str(tmp_path / "hf"), HF_DATASETS_OFFLINE="1", HF_HUB_OFFLINE="1"):
        yield


def test_a_datasets_trajectory_rows_file_is_poisoned_read_back_and_restored(tmp_path):
    src, out, audit = tmp_path / "replay.parquet", tmp_path / "poisoned.parquet", tmp_path / "audit.parquet"
    episodes = pendulum_episodes()
    write_with_datasets(src, episodes)
    assert pq.read_schema(src).metadata.get(b"huggingface"), "datasets writes its features into the file"
    run_sapa(*poison_args(src, out, "trajectory-rows", audit))

    # The file keeps its schema and metadata (plus sapa.provenance), and `datasets` reads it back.
    assert_same_schema(pq.read_schema(src), pq.read_schema(out))
    loaded = load_with_datasets(out, tmp_path / "hf")
    assert loaded.num_rows == len(LENGTHS)
    changed_total = 0
    cumulative = np.cumsum([0, *LENGTHS])
    shares = [math.floor(BUDGET * cumulative[k + 1] + 1e-9) - math.floor(BUDGET * cumulative[k] + 1e-9) for k in range(len(LENGTHS))]
    assert sum(shares) == math.floor(BUDGET * sum(LENGTHS))
    for e, (o, a, r, d) in enumerate(episodes):
        row = loaded[e]
        f32 = lambda v: np.asarray(v, np.float32)  # noqa: E731
        assert np.array_equal(f32(row["observations"]), f32(o)) and np.array_equal(f32(row["rewards"]), f32(r))
        assert row["dones"] == d
        new = np.asarray(row["actions"], np.float32)
        assert new.shape == (LENGTHS[e], 1)
        changed = int((new != np.asarray(a, np.float32)).any(axis=1).sum())
        # The trajectory scope gives each episode its share of floor(eps * N), carried in file order.
        assert changed == shares[e], f"episode {e}: {changed} steps changed, its share is {shares[e]}"
        assert np.all(np.abs(new) <= 2.0), "rewritten actions stay in Pendulum's bounds"
        changed_total += changed
    assert pq.read_table(audit).num_rows == changed_total
    # Every column but the actions is byte-identical to what datasets wrote.
    a_tab, b_tab = pq.read_table(src), pq.read_table(out)
    for name in ("observations", "rewards", "dones"):
        assert a_tab.column(name).equals(b_tab.column(name)), name

    restored = tmp_path / "restored.parquet"
    run_sapa(*restore_args(out, audit, restored, "trajectory-rows"))
    assert_restored_exactly(src, restored)
