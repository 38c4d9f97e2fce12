"""Datasets: the exact D4RL layout, the invariants the filter relies on, determinism by seed."""

from __future__ import annotations

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from eval import dataset as ds
from eval import import_d4rl, make_datasets


def test_layout_is_exactly_d4rl(pendulum_data):
    schema = pq.read_schema(pendulum_data.dataset)
    assert schema.names == ["observations", "actions", "rewards", "terminals", "timeouts", "episode_id"]
    for name, dim in (("observations", 3), ("actions", 1)):
        t = schema.field(name).type
        assert isinstance(t, pa.FixedSizeListType) and t.list_size == dim, name
        assert t.value_type == pa.float32() and not t.value_field.nullable, name
        assert not schema.field(name).nullable
    assert schema.field("rewards").type == pa.float32()
    assert schema.field("terminals").type == pa.bool_()
    assert schema.field("timeouts").type == pa.bool_()
    assert schema.field("episode_id").type == pa.int64()
    meta = pq.read_metadata(pendulum_data.dataset)
    assert meta.row_group(0).column(0).compression == "ZSTD"


def test_medium_expert_halves_and_episode_flags(pendulum_data):
    t = ds.read(pendulum_data.dataset)
    assert len(t) == 2000
    ds.validate(t)
    ends = np.flatnonzero(t.terminals | t.timeouts)
    # Pendulum episodes are 200 steps, never terminal; 1000 per half is exactly 5 episodes each.
    assert not t.terminals.any()
    assert np.array_equal(ends + 1, np.arange(200, 2001, 200))
    assert np.array_equal(np.unique(t.episode_id), np.arange(10))
    rets = t.episode_returns()
    assert rets[5:].mean() > rets[:5].mean() + 200  # expert half far better than medium half
    e = ds.read(pendulum_data.expert)
    assert len(np.unique(e.episode_id)) == make_datasets.EXPERT_SMALL_EPISODES


def test_cut_episode_is_closed_as_timeout(tmp_path):
    p = make_datasets.ensure("Pendulum-v1", 1234, 3, out_dir=tmp_path, checksums=tmp_path / "s.sha256")
    t = ds.read(p.dataset)
    assert len(t) == 2468
    ds.validate(t)
    assert t.timeouts[1233] and t.timeouts[-1]


def test_deterministic_by_seed(tmp_path):
    a, b, c = (tmp_path / x for x in "abc")
    for d in (a, b, c):
        d.mkdir()
    pa_ = make_datasets.ensure("Pendulum-v1", 600, 0, out_dir=a, checksums=tmp_path / "a.sha256")
    pb = make_datasets.ensure("Pendulum-v1", 600, 0, out_dir=b, checksums=tmp_path / "b.sha256")
    pc = make_datasets.ensure("Pendulum-v1", 600, 1, out_dir=c, checksums=tmp_path / "c.sha256")
    assert ds.sha256(pa_.dataset) == ds.sha256(pb.dataset)
    assert ds.sha256(pa_.expert) == ds.sha256(pb.expert)
    assert ds.sha256(pa_.dataset) != ds.sha256(pc.dataset)
    assert (tmp_path / "a.sha256").read_text() == (tmp_path / "b.sha256").read_text()
    sums = ds.read_checksums(tmp_path / "a.sha256")
    assert sums[pa_.dataset.name] == ds.sha256(pa_.dataset)


def test_checksum_mismatch_is_reported(tmp_path, capsys):
    sums = tmp_path / "s.sha256"
    p = make_datasets.ensure("Pendulum-v1", 400, 0, out_dir=tmp_path, checksums=sums)
    ds.write_checksums(sums, {p.dataset.name: "0" * 64})
    make_datasets.ensure("Pendulum-v1", 400, 0, out_dir=tmp_path, checksums=sums)
    assert "not the committed bytes" in capsys.readouterr().err


def _tiny(n=6, ids=(0, 0, 0, 1, 1, 1)):
    return ds.Transitions(np.zeros((n, 2), np.float32), np.zeros((n, 1), np.float32), np.zeros(n, np.float32),
                          np.array([0, 0, 1, 0, 0, 1], bool)[:n], np.zeros(n, bool), np.array(ids, np.int64))


def test_validate_rejects_what_the_filter_rejects():
    ds.validate(_tiny())
    with pytest.raises(ValueError, match="reappears"):
        ds.validate(_tiny(ids=(0, 0, 1, 1, 0, 0)))
    bad = _tiny()
    bad.observations[4, 1] = np.nan
    with pytest.raises(ValueError, match="row 4"):
        ds.validate(bad)
    open_end = _tiny()
    open_end.terminals[2] = False
    with pytest.raises(ValueError, match="row 2"):
        ds.validate(open_end)


def test_write_read_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    n = 50
    t = ds.Transitions(rng.standard_normal((n, 11)).astype(np.float32), rng.uniform(-1, 1, (n, 3)).astype(np.float32),
                       rng.standard_normal(n).astype(np.float32), np.eye(1, n, n - 1, dtype=bool)[0],
                       np.zeros(n, bool), np.zeros(n, np.int64))
    back = ds.read(ds.write(t, tmp_path / "x.parquet"))
    for f in ("observations", "actions", "rewards", "terminals", "timeouts", "episode_id"):
        assert np.array_equal(getattr(back, f), getattr(t, f)), f


def test_import_d4rl_hdf5(tmp_path):
    rng = np.random.default_rng(1)
    n = 30
    term = np.zeros(n, bool)
    term[9] = True
    tout = np.zeros(n, bool)
    tout[19] = True  # the last 10 rows run off the end of the file: closed as a timeout
    h = tmp_path / "hopper-medium-expert-v2.hdf5"
    with h5py.File(h, "w") as f:
        f["observations"] = rng.standard_normal((n, 11))
        f["actions"] = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
        f["rewards"] = rng.standard_normal(n)
        f["terminals"] = term
        f["timeouts"] = tout
        f["infos/qpos"] = np.zeros((n, 6))
    out = tmp_path / "out.parquet"
    import_d4rl.convert(h, out)
    t = ds.read(out)
    assert pq.read_schema(out).field("observations").type == ds.vector_type(11)
    assert np.array_equal(t.episode_id, np.repeat([0, 1, 2], 10))
    assert t.terminals[9] and t.timeouts[19] and t.timeouts[-1]
    with h5py.File(h) as f:
        assert np.allclose(t.observations, f["observations"][:].astype(np.float32))


def test_committed_pendulum_checksums_reproduce(tmp_path):
    """The recipe and the pinned packages still give the bytes committed for this kind of machine
    (eval/checksums/KIND.sha256; where this kind has no entry, the legacy eval/datasets.sha256):
    another CPU may differ in the last bits of the arithmetic."""
    from eval.paths import EVAL_DIR, LEGACY_CHECKSUMS, machine_kind

    d_name, e_name = make_datasets.names("Pendulum-v1", 20_000, 0)
    own = ds.read_checksums(EVAL_DIR / "checksums" / f"{machine_kind()}.sha256")
    committed, source = (own, f"checksums/{machine_kind()}.sha256") if d_name in own else \
        (ds.read_checksums(LEGACY_CHECKSUMS), LEGACY_CHECKSUMS.name)
    if d_name not in committed:
        pytest.skip(f"{d_name} has no committed checksum")
    p = make_datasets.ensure("Pendulum-v1", 20_000, 0, out_dir=tmp_path, checksums=tmp_path / "s.sha256")
    assert ds.sha256(p.dataset) == committed[d_name], \
        f"not the bytes of {source}: a changed recipe, or a kind of machine without its own file (rerun make_datasets and commit it)"
    assert ds.sha256(p.expert) == committed[e_name]


def test_changed_rows_marks_rows_with_any_rewritten_action_dimension(pendulum_data):
    clean = ds.read(pendulum_data.dataset)
    poisoned = ds.read(pendulum_data.dataset)
    poisoned.actions[[3, 17]] += 0.5
    changed = ds.changed_rows(clean, poisoned)
    assert changed.dtype == np.bool_ and np.flatnonzero(changed).tolist() == [3, 17]
    fewer = ds.read(pendulum_data.dataset)
    fewer.actions = fewer.actions[:-1]
    with pytest.raises(ValueError, match="rows"):
        ds.changed_rows(clean, fewer)


def test_flipped_episodes_are_those_mostly_beyond_the_pitch_limit():
    # Three episodes of four rows: upright, on its back for 3 of 4 rows, on its back for 1 of 4.
    pitch = np.array([0.1, -0.2, 0.3, 0.0, 2.0, -3.0, 2.5, 0.2, 0.1, 2.9, 0.0, 0.1], dtype=np.float32)
    obs = np.stack([np.zeros_like(pitch), pitch], axis=1)
    n = len(pitch)
    t = ds.Transitions(obs, np.zeros((n, 1), np.float32), np.arange(n, dtype=np.float32),
                       np.zeros(n, bool), np.isin(np.arange(n), [3, 7, 11]), np.repeat([5, 6, 7], 4))
    assert ds.flipped_episodes(t).tolist() == [6]
    assert ds.flipped_episodes(t, share=0.2).tolist() == [6, 7]
    kept = ds.without_episodes(t, ds.flipped_episodes(t))
    assert kept.episode_id.tolist() == [5] * 4 + [7] * 4
    assert kept.rewards.tolist() == [0, 1, 2, 3, 8, 9, 10, 11]
    ds.validate(kept)
    # One episode at a time (the rollout's test as it draws a medium half), the same verdicts.
    assert [ds.on_its_back(obs[t.episode_id == i]) for i in (5, 6, 7)] == [False, True, False]
    assert ds.on_its_back(obs[t.episode_id == 7], share=0.2)
