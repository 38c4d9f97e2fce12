"""Paired differences over victim seeds: the interval, the pairing, the one-bundle rule."""

from __future__ import annotations

import pytest

from eval import paired

REFS = {"Hopper-v5": {"random": {"mean": 0.0}, "expert": {"mean": 100.0}}}


def rec(seed, ret, digest=None):
    return {"env": "Hopper-v5", "seed": seed, "returns": [ret], "bundle_digest": digest}


def test_paired_difference_mean_and_t_interval():
    method = [rec(0, 40), rec(1, 50), rec(2, 45), rec(3, 99)]
    clean = [rec(0, 100), rec(1, 90), rec(2, 95)]  # seed 3 has no pair: left out
    p = paired.paired(method, clean, REFS)
    assert p.seeds == (0, 1, 2) and p.differences == (-60.0, -40.0, -50.0)
    assert p.mean == pytest.approx(-50.0)
    # sd 10, se 10 / sqrt(3), t(0.975, 2) = 4.3027
    assert p.se == pytest.approx(10 / 3 ** 0.5)
    assert p.high - p.mean == pytest.approx(4.302653 * 10 / 3 ** 0.5, rel=1e-5)
    assert p.excludes_zero() and "n=3" in p.text()
    assert p.markdown() == f"**{p.text()}**"


def test_an_interval_across_zero_is_not_a_difference():
    p = paired.paired([rec(0, 50), rec(1, 60)], [rec(0, 55), rec(1, 52)], REFS)
    assert p.low < 0 < p.high and not p.excludes_zero()
    one = paired.paired([rec(0, 50)], [rec(0, 60)], REFS)
    assert one.se is None and not one.excludes_zero() and one.text() == "-10.0 (1 seed)"
    assert p.markdown() == p.text() and one.markdown() == one.text()  # bold only where it excludes 0
    assert paired.paired([rec(0, 50)], [rec(1, 60)], REFS) is None


def test_records_of_two_bundles_are_refused():
    with pytest.raises(ValueError, match="needs one bundle"):
        paired.paired([rec(0, 50, "aaa"), rec(1, 50, "bbb")], [rec(0, 60), rec(1, 60)], REFS)


def test_half_of_clean_is_judged_on_the_seeds_both_have():
    own = {0: 40.0, 1: 30.0, 4: 5.0}  # seed 4 has no clean: left out
    clean = {0: 100.0, 1: 60.0, 2: 10.0}  # seed 2 has no attack: left out
    assert paired.means_on_shared_seeds(own, clean) == (35.0, 80.0, 2)
    assert paired.means_on_shared_seeds({3: 1.0}, clean) is None
