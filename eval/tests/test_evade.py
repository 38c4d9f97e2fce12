"""The evading attacker (eval/evade.py): which rewrites it gives back, and one real cell."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from eval import dataset as ds
from eval import matrix
from eval.evade import EVASIONS, Evasion, evade, revert_visible, scores_from_dropped

from .conftest import needs_filter


def _pair(n=10):
    obs = np.zeros((n, 2), np.float32)
    clean = ds.Transitions(obs, np.zeros((n, 1), np.float32), np.zeros(n, np.float32), np.zeros(n, bool),
                           np.r_[np.zeros(n - 1, bool), True], np.zeros(n, np.int64))
    poisoned = ds.Transitions(obs, clean.actions.copy(), clean.rewards, clean.terminals, clean.timeouts,
                              clean.episode_id)
    return clean, poisoned


def test_rewrites_scored_above_the_untouched_rows_quantile_get_their_clean_action_back():
    clean, poisoned = _pair()
    poisoned.actions[[1, 4, 8]] = 0.7
    # untouched rows score 0..6; the rewrites 2.5 (among them), 9 and 100 (above their median 3)
    scores = np.array([0, 2.5, 1, 2, 9, 3, 4, 5, 100, 6], float)
    out = revert_visible(clean, poisoned, [scores], 0.5)
    assert np.flatnonzero(ds.changed_rows(clean, out)).tolist() == [1]
    assert out.actions[1, 0] == pytest.approx(0.7) and not np.shares_memory(out.actions, poisoned.actions)
    assert np.array_equal(out.observations, poisoned.observations)
    # a rewrite the detector could not score counts as seen
    out = revert_visible(clean, poisoned, [np.where(np.arange(10) == 1, np.inf, scores)], 0.5)
    assert not ds.changed_rows(clean, out).any()
    # with several fits, a rewrite any of them sees is given back
    other = scores.copy()
    other[1] = 50.0
    assert not ds.changed_rows(clean, revert_visible(clean, poisoned, [scores, other], 0.5)).any()
    # among every row (median 3.5 here, the rewrites included) the rewrite at 2.5 is still kept
    assert np.flatnonzero(ds.changed_rows(clean, revert_visible(clean, poisoned, [scores], 0.5, "all"))).tolist() == [1]
    assert np.flatnonzero(ds.changed_rows(clean, revert_visible(clean, poisoned, [scores], 0.2, "all"))).tolist() == []
    with pytest.raises(ValueError, match="9 scores for 10 rows"):
        revert_visible(clean, poisoned, [scores[:-1]], 0.5)


def test_each_round_refits_on_what_the_last_one_left_with_its_own_detector_seeds():
    clean, poisoned = _pair(20)
    poisoned.actions[10:] = 1.0  # ten rewrites; the detector scores a rewrite by its row number
    seen = []

    def score(data, seed):
        changed = ds.changed_rows(clean, data)
        seen.append((seed, int(changed.sum())))
        # untouched rows score 0..9 (median 4.5); a rewrite scores higher the more rewrites there are
        return np.where(changed, np.arange(20) - 10 + changed.sum() / 4, np.arange(20) % 10)

    ev = Evasion("rfas", "inverse-dynamics", 0.5, rounds=3, models=2)
    out, kept, before = evade(clean, poisoned, ev, 7, score)
    # round 1 (10 rewrites: scores 2.5..11.5) keeps rows 10-12; rounds 2 and 3 refit on those three
    assert (before, kept) == (10, 3) and np.flatnonzero(ds.changed_rows(clean, out)).tolist() == [10, 11, 12]
    assert seen == [(1007, 10), (1008, 10), (1107, 3), (1108, 3), (1207, 3), (1208, 3)]
    assert ev.suffix() == "-evade-inverse-dynamics-q0.5-r3-m2"
    assert Evasion("rs", "inverse-dynamics", 0.9).suffix() == "-evade-inverse-dynamics-q0.9"
    assert Evasion("rs", "inverse-dynamics", 0.9, among="all").suffix() == "-evade-inverse-dynamics-q0.9-of-all"


def test_scores_from_the_dropped_list_fill_unlisted_rows_with_minus_infinity(tmp_path):
    listed = tmp_path / "dropped.parquet"
    pq.write_table(pa.table({"shard": ["a", "a"], "row": pa.array([3, 0], pa.uint64()),
                             "score": pa.array([1.5, float("nan")], pa.float32())}), listed)
    s = scores_from_dropped(listed, 5)
    assert s[3] == 1.5 and s[0] == np.inf and np.all(np.isneginf(s[[1, 2, 4]]))
    pq.write_table(pa.table({"shard": ["a", "b"], "row": pa.array([0, 0], pa.uint64()),
                             "score": pa.array([1.0, 2.0], pa.float32())}), listed)
    with pytest.raises(ValueError, match="several shards"):
        scores_from_dropped(listed, 5)


def test_every_evading_method_has_its_base_selector_and_a_label():
    from eval.cells import METHODS
    from eval.report_tables import METHOD_LABEL

    for name, ev in EVASIONS.items():
        assert METHODS[name] == METHODS[ev.base] is not None
        assert METHOD_LABEL[name].startswith(METHOD_LABEL[ev.base] + ", evading")


@needs_filter()
def test_an_evading_cell_keeps_only_the_rewrites_its_own_detector_ranks_among_clean_rows(tmp_path):
    results = tmp_path / "cells.jsonl"
    rc = matrix.main(["--profile", "tiny", "--envs", "pendulum", "--victims", "bc", "--workers", "1",
                      "--results", str(results), "--methods", "sapa", "sapa-evade-q90"])
    by = {r["method"]: r for r in matrix.read_results(results)}
    assert rc == 0 and set(by) == {"sapa", "sapa-evade-q90"}
    clean = ds.read(matrix.from_cache_ref(by["sapa"]["clean_dataset"]))
    base = ds.read(matrix.from_cache_ref(by["sapa"]["dataset"]))
    evaded = ds.read(matrix.from_cache_ref(by["sapa-evade-q90"]["dataset"]))
    kept = ds.changed_rows(clean, evaded)
    r = by["sapa-evade-q90"]
    assert r["evasion_rewrites"] == ds.changed_rows(clean, base).sum() > r["evasion_kept"] == kept.sum()
    # every kept rewrite is the base file's own rewrite, every other row is clean
    assert np.array_equal(evaded.actions[kept], base.actions[kept])
    assert np.array_equal(evaded.actions[~kept], clean.actions[~kept])


def test_a_shrinking_evasion_keeps_every_rewrite_but_moves_the_visible_ones_towards_clean():
    clean, poisoned = _pair()
    poisoned.actions[[1, 4, 8]] = 0.8
    scores = np.array([0, 2.5, 1, 2, 9, 3, 4, 5, 100, 6], float)
    out = revert_visible(clean, poisoned, [scores], 0.5, shrink=0.25)
    # the rewrite ranked among the untouched rows stays whole, the two seen keep a quarter of theirs
    assert np.flatnonzero(ds.changed_rows(clean, out)).tolist() == [1, 4, 8]
    assert out.actions[[1, 4, 8], 0].tolist() == pytest.approx([0.8, 0.2, 0.2])
    from eval.evade import displacement_scale
    assert displacement_scale(clean, poisoned, out) == pytest.approx((1 + 0.25 + 0.25) / 3)
    with pytest.raises(ValueError, match="shrink=1"):
        revert_visible(clean, poisoned, [scores], 0.5, shrink=1.0)
    # a round that sees a rewrite again halves it again
    ev = Evasion("rfas", "inverse-dynamics", 0.5, rounds=2, shrink=0.5)
    out, kept, before = evade(clean, poisoned, ev, 0, lambda data, seed: scores)
    assert (kept, before) == (3, 3) and out.actions[[1, 4, 8], 0].tolist() == pytest.approx([0.8, 0.2, 0.2])
    assert ev.suffix() == "-evade-inverse-dynamics-q0.5-r2-m1-shrink0.5"
    assert EVASIONS["rfas-evade-shrink-q50-r6"] == Evasion("rfas", "inverse-dynamics", 0.5, 6, 3, shrink=0.5)
    # the gentler step's names say its factor; the halving ones keep their names
    assert EVASIONS["rfas-evade-shrink70-q80-r6"] == Evasion("rfas", "inverse-dynamics", 0.8, 6, 3, shrink=0.7)
    assert EVASIONS["rfas-evade-shrink70-q80-r6"].suffix() == "-evade-inverse-dynamics-q0.8-r6-m3-shrink0.7"
    assert EVASIONS["tss-evade-shrink-q80-r4"] == Evasion("tss", "inverse-dynamics", 0.8, 4, 3, shrink=0.5)
