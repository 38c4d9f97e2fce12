"""The GPU machine's packing: a poisoned or defended file travels as a patch against its clean
one and must come back equal; merging returned records skips smoke tests and cells already there."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from eval import device
from eval.results import append_result, read_results


def table(actions: np.ndarray, n_other: int = 3) -> pa.Table:
    rows = len(actions)
    obs = np.arange(rows * n_other, dtype=np.float32).reshape(rows, n_other)
    fsl = lambda a: pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])  # noqa: E731
    return pa.table({"episode": pa.array(np.arange(rows) // 4, type=pa.int64()), "observations": fsl(obs),
                     "actions": fsl(actions.astype(np.float32)), "rewards": pa.array(np.ones(rows, np.float32))})


def test_a_poisoning_round_trips_through_its_patch(tmp_path):
    rng = np.random.default_rng(0)
    clean_actions = rng.normal(size=(40, 2))
    poisoned_actions = clean_actions.copy()
    poisoned_actions[[3, 17, 30]] = rng.normal(size=(3, 2))
    clean, poisoned = table(clean_actions), table(poisoned_actions)
    patch = device.make_patch(clean, poisoned)
    assert patch["keep"] is None and list(patch["changed"]) == [3, 17, 30]
    device.save_patch(tmp_path / "p.npz", patch)
    rebuilt = device.apply_patch(clean, device.load_patch(tmp_path / "p.npz"))
    assert rebuilt.equals(poisoned)
    assert device.content_digest(rebuilt) == device.content_digest(poisoned) != device.content_digest(clean)


def test_a_defence_that_drops_rows_round_trips_and_a_wrong_clean_file_is_refused():
    rng = np.random.default_rng(1)
    actions = rng.normal(size=(40, 2))
    clean = table(actions)
    kept = [i for i in range(40) if i % 5 != 2]
    poisoned = actions.copy()
    poisoned[8] += 1.0  # a kept row (7 is dropped)
    defended = table(poisoned).take(pa.array(kept))
    patch = device.make_patch(clean, defended)
    assert list(patch["keep"]) == kept and len(patch["changed"]) == 1
    assert device.apply_patch(clean, patch).equals(defended)
    other = table(actions + 0.5)
    with pytest.raises(ValueError, match="digest"):
        device.apply_patch(other, patch)
    with pytest.raises(ValueError, match="no row of the clean file"):
        device.make_patch(clean, table(actions[::-1].copy()).take(pa.array([0])).set_column(
            0, "episode", pa.array([99], type=pa.int64())))


def test_merge_skips_smoke_tests_and_cells_already_recorded(tmp_path):
    base = {"env": "Hopper-v5", "victim": "iql", "method": "sapa", "seed": 0, "budget": 0.1,
            "rewrite": "neighbours-value", "profile": "proof", "n_updates": 50000, "score": 40.0,
            "dataset_name": "Hopper-v5-medium-expert-100k-s0.parquet", "scope": "trajectory", "defence": None}
    results, returned = tmp_path / "cells.jsonl", tmp_path / "returned.jsonl"
    append_result(base, results)  # the CPU's seed 0
    append_result(base | {"device": "cuda"}, returned)  # the GPU's seed 0: another cell
    append_result(base | {"device": "cuda"}, returned)  # returned twice: added once
    append_result(base | {"device": "cuda", "seed": 1, "n_updates": 300, "smoke_test": True}, returned)
    assert device.merge(returned, results) == 0
    recs = read_results(results)
    assert [(r.get("device"), r["seed"]) for r in recs] == [(None, 0), ("cuda", 0)]
