"""eval.selection: the profile of a poisoned file's rewritten rows, on hand-made data."""

from __future__ import annotations

import numpy as np
import pytest

from eval import dataset as ds
from eval import selection


def transitions(n_episodes: int = 4, length: int = 10) -> ds.Transitions:
    n = n_episodes * length
    rng = np.random.default_rng(0)
    timeouts = np.zeros(n, bool)
    timeouts[length - 1::length] = True
    return ds.Transitions(rng.normal(size=(n, 3)).astype(np.float32), rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                          np.arange(n, dtype=np.float32), np.zeros(n, bool), timeouts,
                          np.repeat(np.arange(n_episodes), length).astype(np.int64))


def test_step_in_episode_restarts_at_each_episode():
    ids = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2])
    assert selection.step_in_episode(ids).tolist() == [0, 1, 2, 0, 1, 0, 1, 2, 3]


def test_profile_counts_only_changed_rows():
    clean = transitions()
    actions = clean.actions.copy()
    picked = [0, 1, 30, 31]  # first two steps of episode 0 (medium half) and of episode 3 (expert half)
    actions[picked] += np.array([3.0, 4.0], np.float32)  # each moved by exactly 5 in L2
    poisoned = ds.Transitions(clean.observations, actions, clean.rewards, clean.terminals, clean.timeouts,
                              clean.episode_id)
    p = selection.profile(clean, poisoned, expert_from=20)
    assert p.rewritten == 4 and p.rows == 40
    assert p.expert_share == pytest.approx(0.5)
    assert p.reward_picked == pytest.approx(np.mean(picked)) and p.reward_all == pytest.approx(19.5)
    assert p.position_picked == pytest.approx(0.5) and p.position_all == pytest.approx(4.5)
    assert p.shift == pytest.approx(5.0, rel=1e-5)
    assert selection.profile(clean, poisoned).expert_share is None
    assert p.line("sapa").startswith("| sapa | 0.100 | 0.50 |")


def test_profile_refuses_reordered_or_unchanged_files():
    clean = transitions()
    with pytest.raises(ValueError, match="no action"):
        selection.profile(clean, clean)
    shuffled = ds.Transitions(clean.observations[::-1].copy(), clean.actions, clean.rewards, clean.terminals,
                              clean.timeouts, clean.episode_id)
    with pytest.raises(ValueError, match="order"):
        selection.profile(clean, shuffled)


def test_expert_start_reads_the_datasets_metadata(pendulum_data):
    assert selection.expert_start(pendulum_data.dataset) == 1000
    assert selection.expert_start(pendulum_data.expert) is None
