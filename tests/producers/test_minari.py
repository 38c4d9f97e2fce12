"""sapa-filter against datasets written by the real Minari (0.5.4), read back by Minari.

Run in the minari venv: "$(scripts/install-producers.sh minari | tail -n 1)/bin/python" -m pytest tests/producers/test_minari.py

Minari's Parquet storage (DataCollector(env, data_format="parquet")) writes, under <id>/data/:
metadata.json (the dataset's) and, per episode n, n/part-0.parquet plus n/metadata.json. An
episode file has no episode id column (the directory name is the id, pyarrow's directory
partitioning) and holds steps + 1 rows: the last row carries the final observation, with
actions, rewards, terminations and truncations zero-filled. Minari maps each record batch of
an episode directory to one episode, so a file must stay one row group, and any other file in
an episode directory (not metadata.json, not named ._*) breaks loading. Its default HDF5
storage writes <id>/data/main_data.hdf5 plus metadata.json.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import (
    MINARI_ID, assert_budget_changes, assert_column_identical, assert_restored_exactly, assert_same_bytes,
    assert_same_schema, changed_rows, env_vars, files_under, make_minari_dataset, poison_args,
    raw_bits, restore_args, row_group_sizes, run_sapa, vectors,
)

pytestmark = pytest.mark.skipif(importlib.util.find_spec("minari") is None, reason="minari is not installed (scripts/install-producers.sh minari)")

COLUMNS = ["observations", "actions", "rewards", "terminations", "truncations"]
ACTION_LOW, ACTION_HIGH = -2.0, 2.0


def load(datasets_path: Path, dataset_id: str = MINARI_ID):
    import minari
    with env_vars(MINARI_DATASETS_PATH=datasets_path):
        return minari.load_dataset(dataset_id)


def episode_dirs(root: Path) -> list[str]:
    return sorted((p.name for p in (root / "data").iterdir() if p.is_dir()), key=int)


# --- fixtures -----------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def parquet_src(tmp_path_factory) -> Path:
    """A 30-episode Pendulum dataset in Minari's Parquet storage: <tmp>/datasets/pendulum-random-v0."""
    return make_minari_dataset(tmp_path_factory.mktemp("minari-parquet") / "datasets", "parquet")


@pytest.fixture(scope="session")
def hdf5_src(tmp_path_factory) -> Path:
    """The same episodes in Minari's default HDF5 storage."""
    return make_minari_dataset(tmp_path_factory.mktemp("minari-hdf5") / "datasets", None)


def poison(src: Path, work: Path):
    """Runs `sapa-filter SRC/data OUT/data --layout minari ...`; returns (out root, audit file)."""
    out = work / "out" / MINARI_ID
    out.mkdir(parents=True)  # the tool writes OUT/data itself
    audit = work / "audit.parquet"
    run_sapa(*poison_args(src / "data", out / "data", "minari", audit))
    assert audit.is_file(), "no audit file written"
    return out, audit


@pytest.fixture(scope="module")
def parquet_poisoned(parquet_src, tmp_path_factory):
    return poison(parquet_src, tmp_path_factory.mktemp("minari-parquet-poisoned"))


# --- the checks, shared by the tool's output and a plain copy -------------------------------------

def check_parquet_copy(src: Path, out: Path, poisoned: bool) -> int:
    """Checks OUT (a Minari Parquet dataset root) against SRC; returns the number of changed actions.

    Everything but the actions of real steps is kept: files, metadata.json bytes, schemas,
    row groups, the other columns and the padding row, bit for bit; Minari loads it with the
    same episodes. POISONED: about BUDGET of the real steps have new actions, inside the bounds.
    """
    assert files_under(out / "data") == files_under(src / "data"), "OUT has other files than IN (Minari reads every file of an episode directory)"
    for name in files_under(src / "data", suffix=".json"):
        assert_same_bytes(src / "data" / name, out / "data" / name)

    changed, steps = 0, 0
    for ep in episode_dirs(src):
        a, b = src / "data" / ep / "part-0.parquet", out / "data" / ep / "part-0.parquet"
        assert_same_schema(pq.read_schema(a), pq.read_schema(b), where=f"episode {ep}: ")
        assert row_group_sizes(b) == row_group_sizes(a) == [pq.ParquetFile(a).metadata.num_rows], f"episode {ep}: one row group"
        ta, tb = pq.read_table(a), pq.read_table(b)
        for name in ("observations", "rewards", "terminations", "truncations"):
            assert_column_identical(ta, tb, name, where=f"episode {ep}: ")
        # The padding row (the final observation, zero-filled action) is no step: never selected.
        assert tb.slice(ta.num_rows - 1).equals(ta.slice(ta.num_rows - 1)), f"episode {ep}: padding row changed"
        assert np.array_equal(raw_bits(vectors(tb.column("actions"))[-1]), raw_bits(vectors(ta.column("actions"))[-1]))
        mask = changed_rows(ta.column("actions"), tb.column("actions"))
        assert not mask[-1]
        changed += int(mask.sum())
        steps += ta.num_rows - 1
        new = vectors(tb.column("actions"))[:-1][mask[:-1]]
        assert np.all((new >= ACTION_LOW) & (new <= ACTION_HIGH)), f"episode {ep}: rewritten actions outside the bounds"

    # Minari reads it as the same dataset.
    dsa, dsb = load(src.parent), load(out.parent)
    assert dsb.total_episodes == dsa.total_episodes == len(episode_dirs(src))
    assert dsb.total_steps == dsa.total_steps == steps
    loaded_changed = 0
    for ea, eb in zip(dsa.iterate_episodes(), dsb.iterate_episodes(), strict=True):
        assert ea.id == eb.id
        for field in ("observations", "rewards", "terminations", "truncations"):
            va, vb = getattr(ea, field), getattr(eb, field)
            assert va.dtype == vb.dtype and va.shape == vb.shape, f"episode {ea.id}: {field}"
            assert np.array_equal(va, vb), f"episode {ea.id}: {field} changed"
        assert eb.actions.shape == ea.actions.shape == (len(ea.rewards), 1) and eb.actions.dtype == ea.actions.dtype
        loaded_changed += int((raw_bits(eb.actions) != raw_bits(ea.actions)).any(axis=1).sum())
    assert loaded_changed == changed

    assert_budget_changes(changed, steps, poisoned)
    return changed


# --- Parquet storage ----------------------------------------------------------------------------

def test_producer_writes_the_layout_the_tool_expects(parquet_src):
    """What the minari layout relies on, as Minari 0.5.4 writes it (no tool needed)."""
    meta = json.loads((parquet_src / "data" / "metadata.json").read_text())
    assert meta["data_format"] == "parquet" and meta["total_episodes"] == 30 and meta["minari_version"] == "0.5.4"
    eps = episode_dirs(parquet_src)
    assert eps == [str(i) for i in range(30)]
    assert files_under(parquet_src / "data") == sorted(["metadata.json"] + [f"{e}/{n}" for e in eps for n in ("metadata.json", "part-0.parquet")])
    lengths = []
    for ep in eps:
        f = pq.ParquetFile(parquet_src / "data" / ep / "part-0.parquet")
        schema = f.schema_arrow
        assert schema.names == COLUMNS, "no episode_id column: the directory is the episode"
        assert str(schema.field("observations").type) == "fixed_size_list<element: float>[3]"
        assert str(schema.field("actions").type) == "fixed_size_list<element: float>[1]"
        assert [str(schema.field(c).type) for c in COLUMNS[2:]] == ["double", "bool", "bool"]
        steps = json.loads((parquet_src / "data" / ep / "metadata.json").read_text())["total_steps"]
        assert f.metadata.num_rows == steps + 1 and f.metadata.num_row_groups == 1
        last = f.read().slice(steps).to_pylist()[0]
        assert last["actions"] == [0.0] and last["rewards"] == 0.0 and not last["terminations"] and not last["truncations"]
        assert any(v != 0.0 for v in last["observations"]), "the padding row holds the final observation"
        lengths.append(steps)
    assert sum(lengths) == meta["total_steps"]
    assert len(set(lengths)) > 10, "episodes of different lengths"


def test_checks_pass_on_a_plain_copy(parquet_src, tmp_path):
    """The checks of the next test, on an unpoisoned copy: they hold, with no action changed."""
    out = tmp_path / "datasets" / MINARI_ID
    shutil.copytree(parquet_src, out)
    assert check_parquet_copy(parquet_src, out, poisoned=False) == 0


def test_poisoned_copy_loads_and_only_actions_of_real_steps_change(parquet_src, parquet_poisoned):
    out, _ = parquet_poisoned
    check_parquet_copy(parquet_src, out, poisoned=True)


def test_restore_gives_the_original_back(parquet_src, parquet_poisoned, tmp_path):
    poisoned, audit = parquet_poisoned
    restored = tmp_path / "restored" / MINARI_ID
    restored.mkdir(parents=True)
    run_sapa(*restore_args(poisoned / "data", audit, restored / "data", "minari"))
    assert files_under(restored / "data") == files_under(parquet_src / "data")
    for name in files_under(parquet_src / "data"):
        assert_restored_exactly(parquet_src / "data" / name, restored / "data" / name)
    for ea, eb in zip(load(parquet_src.parent).iterate_episodes(), load(restored.parent).iterate_episodes(), strict=True):
        assert np.array_equal(raw_bits(ea.actions), raw_bits(eb.actions)), f"episode {ea.id}: actions not restored"


# --- HDF5 storage (Minari's default) ------------------------------------------------------------

def h5_attrs(obj) -> dict:
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in obj.attrs.items()}


def check_hdf5_copy(src: Path, out: Path, poisoned: bool) -> int:
    """Checks OUT (a Minari HDF5 dataset root) against SRC; returns the number of changed actions."""
    import h5py

    assert files_under(out / "data") == files_under(src / "data") == ["main_data.hdf5", "metadata.json"]
    assert_same_bytes(src / "data" / "metadata.json", out / "data" / "metadata.json")
    changed, steps = 0, 0
    with h5py.File(src / "data" / "main_data.hdf5", "r") as fa, h5py.File(out / "data" / "main_data.hdf5", "r") as fb:
        assert h5_attrs(fb) == h5_attrs(fa)
        assert sorted(fb.keys()) == sorted(fa.keys())
        for ep in fa.keys():
            ga, gb = fa[ep], fb[ep]
            assert h5_attrs(gb) == h5_attrs(ga), f"{ep}: attributes"
            assert sorted(gb.keys()) == sorted(ga.keys()), f"{ep}: members"
            for name in ga.keys():
                if isinstance(ga[name], h5py.Group):
                    assert sorted(gb[name].keys()) == sorted(ga[name].keys()), f"{ep}/{name}"
                    continue
                da, db = ga[name], gb[name]
                assert (db.dtype, db.shape) == (da.dtype, da.shape), f"{ep}/{name}: dtype or shape"
                assert h5_attrs(db) == h5_attrs(da), f"{ep}/{name}: attributes"
                va, vb = da[()], db[()]
                if name == "actions":
                    mask = (raw_bits(va) != raw_bits(vb)).reshape(len(va), -1).any(axis=1)
                    changed += int(mask.sum())
                    steps += len(va)
                    assert np.all((vb >= ACTION_LOW) & (vb <= ACTION_HIGH))
                elif va.dtype.kind == "f":
                    assert np.array_equal(raw_bits(va), raw_bits(vb)), f"{ep}/{name} changed"
                else:
                    assert np.array_equal(va, vb), f"{ep}/{name} changed"
    dsa, dsb = load(src.parent), load(out.parent)
    assert dsb.total_episodes == dsa.total_episodes and dsb.total_steps == dsa.total_steps == steps
    for ea, eb in zip(dsa.iterate_episodes(), dsb.iterate_episodes(), strict=True):
        assert ea.id == eb.id and np.array_equal(ea.observations, eb.observations) and np.array_equal(ea.rewards, eb.rewards)
        assert eb.actions.shape == ea.actions.shape
    if poisoned:
        assert changed > 0 and 0.05 * steps <= changed <= 0.15 * steps, f"{changed} of {steps} steps changed"
    else:
        assert changed == 0
    return changed


def test_producer_hdf5_layout(hdf5_src):
    """Minari's default storage: one group per episode, actions with as many rows as steps (no tool needed)."""
    import h5py
    assert files_under(hdf5_src / "data") == ["main_data.hdf5", "metadata.json"]
    meta = json.loads((hdf5_src / "data" / "metadata.json").read_text())
    assert meta["data_format"] == "hdf5"
    with h5py.File(hdf5_src / "data" / "main_data.hdf5", "r") as f:
        assert sorted(f.keys(), key=lambda k: int(k.split("_")[1])) == [f"episode_{i}" for i in range(30)]
        total = 0
        for ep in f.values():
            n = int(ep.attrs["total_steps"])
            assert sorted(ep.keys()) == ["actions", "infos", "observations", "rewards", "terminations", "truncations"]
            assert (ep["actions"].dtype, ep["actions"].shape) == (np.float32, (n, 1))
            assert (ep["observations"].dtype, ep["observations"].shape) == (np.float32, (n + 1, 3))
            assert ep["rewards"].shape == ep["terminations"].shape == ep["truncations"].shape == (n,)
            total += n
    assert total == meta["total_steps"]


def test_hdf5_checks_pass_on_a_plain_copy(hdf5_src, tmp_path):
    out = tmp_path / "datasets" / MINARI_ID
    shutil.copytree(hdf5_src, out)
    assert check_hdf5_copy(hdf5_src, out, poisoned=False) == 0


def test_hdf5_poisoned_copy_loads_and_only_actions_change(hdf5_src, tmp_path):
    out, audit = poison(hdf5_src, tmp_path)
    check_hdf5_copy(hdf5_src, out, poisoned=True)
    restored = tmp_path / "restored" / MINARI_ID
    restored.mkdir(parents=True)
    run_sapa(*restore_args(out / "data", audit, restored / "data", "minari"))
    import h5py
    with h5py.File(hdf5_src / "data" / "main_data.hdf5", "r") as fa, h5py.File(restored / "data" / "main_data.hdf5", "r") as fb:
        for ep in fa.keys():
            assert np.array_equal(raw_bits(fa[ep]["actions"][()]), raw_bits(fb[ep]["actions"][()])), f"{ep}: actions not restored"
    assert check_hdf5_copy(hdf5_src, restored, poisoned=False) == 0
    # The actions are written back in place: the file h5py wrote comes back byte for byte.
    assert_same_bytes(hdf5_src / "data" / "main_data.hdf5", restored / "data" / "main_data.hdf5")
