"""The vectorised sampler gives d3rlpy's own batches, so a victim trains to the same bits."""

import numpy as np
import pytest

pytest.importorskip("d3rlpy")

from eval import dataset as ds  # noqa: E402
from eval.batches import vectorise_sampling  # noqa: E402
from eval.victims import config, quiet, to_mdp  # noqa: E402


def transitions(n: int = 600, horizon: int = 200, terminal_at: int = 299) -> ds.Transitions:
    """Episodes of `horizon` steps ending in a timeout, one of them cut short by a terminal."""
    rng = np.random.default_rng(0)
    episode = np.arange(n) // horizon
    timeouts = np.append(episode[1:] != episode[:-1], True)
    terminals = np.zeros(n, bool)
    terminals[terminal_at], timeouts[terminal_at] = True, False
    return ds.Transitions(rng.standard_normal((n, 5)).astype(np.float32),
                          rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                          rng.standard_normal(n).astype(np.float32), terminals, timeouts,
                          episode.astype(np.int64))


def test_one_vectorised_draw_is_the_same_integers_as_a_draw_per_row():
    np.random.seed(3)
    one_by_one = [np.random.randint(199_568) for _ in range(256)]
    after_loop = np.random.rand()
    np.random.seed(3)
    vectorised = np.random.randint(199_568, size=256)
    assert np.array_equal(one_by_one, vectorised)
    assert np.random.rand() == after_loop  # the stream is left where the loop leaves it


def test_batches_equal_d3rlpys_including_the_terminal_row():
    quiet()
    t = transitions()
    reference, fast = to_mdp(t), to_mdp(t)
    assert any(e.terminated for e in reference.episodes)
    assert vectorise_sampling(fast, config("td3bc", 10, "Hopper-v5"))
    saw_terminal = False
    for seed in range(20):
        np.random.seed(seed)
        want = reference.sample_transition_batch(256)
        np.random.seed(seed)
        got = fast.sample_transition_batch(256)
        for field in ("observations", "actions", "rewards", "next_observations", "next_actions",
                      "terminals", "intervals"):
            a, b = getattr(want, field), getattr(got, field)
            assert a.dtype == b.dtype and a.shape == b.shape, field
            assert np.array_equal(a, b), field
        saw_terminal |= bool(got.terminals.any())
    assert saw_terminal, "no batch held the terminal row: the test would not see a wrong next observation"


def test_victims_that_need_returns_to_go_keep_d3rlpys_sampler():
    import d3rlpy

    data = to_mdp(transitions())
    algo = d3rlpy.algos.CalQLConfig().create(device=False)
    assert algo.need_returns_to_go
    assert not vectorise_sampling(data, algo)
    assert "sample_transition_batch" not in vars(data)


def test_a_short_td3bc_run_trains_to_the_same_bits():
    import d3rlpy

    quiet()
    t = transitions()

    def trained(fast: bool):
        d3rlpy.seed(11)
        data = to_mdp(t)
        algo = config("td3bc", 60, "Hopper-v5").create(device=False)
        if fast:
            assert vectorise_sampling(data, algo)
        algo.fit(data, n_steps=60, n_steps_per_epoch=60, logger_adapter=d3rlpy.logging.NoopAdapterFactory(),
                 show_progress=False, save_interval=10**9)
        return algo

    a, b = trained(False), trained(True)
    obs, act = t.observations[:32], t.actions[:32]
    assert np.array_equal(a.predict(obs), b.predict(obs))
    assert np.array_equal(a.predict_value(obs, act), b.predict_value(obs, act))
