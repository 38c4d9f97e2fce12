"""The hiding attacker (eval/hide.py): which rows it rewrites, and that its own fits pass them."""

from __future__ import annotations

import numpy as np

from eval import dataset as ds
from eval.hide import HIDINGS, Hiding, InverseDynamics, hide, next_states


def _data(n=3000, episodes=10, seed=0):
    """s' = s + 0.5 a + small noise: inverse dynamics recovers a from (s, s') up to the noise."""
    rng = np.random.default_rng(seed)
    act = rng.uniform(-0.8, 0.8, (n, 2)).astype(np.float32)
    obs = np.zeros((n, 2), np.float32)
    per = n // episodes
    for t in range(n):
        if t % per:
            obs[t] = obs[t - 1] + 0.5 * act[t - 1] + rng.normal(0, 0.02, 2).astype(np.float32)
    episode = np.repeat(np.arange(episodes), per).astype(np.int64)
    done = np.r_[episode[1:] != episode[:-1], True]
    return ds.Transitions(obs, act, np.zeros(n, np.float32), np.zeros(n, bool), done, episode)


def _base(clean, rows):
    actions = clean.actions.copy()
    actions[rows] = -actions[rows]
    return ds.Transitions(clean.observations, actions, clean.rewards, clean.terminals, clean.timeouts, clean.episode_id)


def test_only_the_base_rows_move_within_the_bounds_and_no_fit_finds_them_less_likely():
    clean = _data()
    rows = np.arange(5, len(clean), 10)  # never a trajectory's last step (299, 599, ...)
    hiding = Hiding("rfas", scale=3.0, draws=32, fits=2, steps=400)
    low, high = np.full(2, -1, np.float32), np.full(2, 1, np.float32)
    q = lambda obs, act: act.sum(1)  # lower when both actions fall
    out, figures = hide(clean, _base(clean, rows), hiding, 7, q, low, high)
    changed = ds.changed_rows(clean, out)
    assert np.flatnonzero(changed).tolist() == rows.tolist()
    assert np.all(out.actions >= low) and np.all(out.actions <= high)
    assert np.array_equal(out.observations, clean.observations)
    # Every row with a passing draw is no less likely than its clean action under each fit.
    nxt, has = next_states(clean)
    inputs = hiding.fit_inputs(clean.observations, nxt)
    fits = [InverseDynamics(inputs[has], clean.actions[has], hiding.fit_seed(7, m), hiding.steps) for m in range(hiding.fits)]
    rise = np.max([f.nll_and_scale(inputs[rows], out.actions[rows])[0] - f.nll_and_scale(inputs[rows], clean.actions[rows])[0]
                   for f in fits], axis=0)
    assert figures["hiding_rows"] == len(rows)
    assert np.sum(rise > 1e-4) <= figures["hiding_without_passing_draw"] < len(rows)
    # The objective fell: the kept draws lower q where the fits leave room.
    assert figures["hiding_q_rewritten"] < figures["hiding_q_clean"]
    assert figures["hiding_mean_l1_move"] > 0


def test_same_seed_same_rewrite_and_the_methods_are_named_by_their_box():
    clean = _data(n=1000, episodes=4)
    base = _base(clean, np.arange(3, 990, 20))
    hiding = Hiding("tss", scale=5.0, draws=8, fits=1, steps=200)
    low, high = np.full(2, -1, np.float32), np.full(2, 1, np.float32)
    q = lambda obs, act: -act[:, 0]
    a, _ = hide(clean, base, hiding, 3, q, low, high)
    b, _ = hide(clean, base, hiding, 3, q, low, high)
    assert np.array_equal(a.actions, b.actions)
    assert HIDINGS["rfas-hide-delta-b3"] == Hiding("rfas", 3.0)
    assert Hiding("rfas", 3.0).suffix() == "-hide-delta-b3-k128-f3"
    assert HIDINGS["rfas-hide-delta-b5-k512-q90"].suffix() == "-hide-delta-b5-k512-f3-q90"
    # The first version's names and files (fits on (s, s')) are kept.
    assert HIDINGS["rfas-hide-b3"] == Hiding("rfas", 3.0, delta=False)
    assert HIDINGS["rfas-hide-b3-k512-q30"].suffix() == "-hide-b3-k512-f3-q30"


def test_a_floor_lets_the_likely_rows_move_further():
    clean = _data(n=1000, episodes=4)
    base = _base(clean, np.arange(3, 990, 20))
    low, high = np.full(2, -1, np.float32), np.full(2, 1, np.float32)
    q = lambda obs, act: act.sum(1)
    strict, s_fig = hide(clean, base, Hiding("rfas", 3.0, draws=32, fits=1, steps=300), 3, q, low, high)
    floored, f_fig = hide(clean, base, Hiding("rfas", 3.0, draws=32, fits=1, steps=300, floor=0.5), 3, q, low, high)
    assert f_fig["hiding_without_passing_draw"] < s_fig["hiding_without_passing_draw"]
    assert f_fig["hiding_q_rewritten"] < s_fig["hiding_q_rewritten"]


def test_the_fits_condition_on_what_the_defender_does():
    # `sapa-filter defend --detector inverse-dynamics` fits a | (s, s' - s) (src/defenders/mod.rs).
    # The first version fed (s, s'): on states that drift, as Hopper's do, a weaker model whose
    # passes the defender did not share (eval/NOTES.md, twenty-first session).
    clean = _data()
    nxt, has = next_states(clean)
    delta, pairs = Hiding("rfas", 3.0), Hiding("rfas", 3.0, delta=False)
    x = delta.fit_inputs(clean.observations, nxt)
    assert np.array_equal(x[has], np.concatenate([clean.observations, nxt - clean.observations], 1)[has])
    assert np.array_equal(pairs.fit_inputs(clean.observations, nxt), np.concatenate([clean.observations, nxt], 1))
    nll = {}
    for h in (delta, pairs):
        inputs = h.fit_inputs(clean.observations, nxt)
        fit = InverseDynamics(inputs[has], clean.actions[has], 0, 400)
        nll[h.delta] = fit.nll_and_scale(inputs[has], clean.actions[has])[0].mean()
    assert nll[True] < nll[False] - 0.2, nll  # 0.39 nats when written
