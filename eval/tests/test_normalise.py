"""Normalisation maths: score = 100 * (R - R_random) / (R_expert - R_random)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eval import envs


def test_endpoints_and_linearity():
    assert envs.normalised_score(10.0, 10.0, 110.0) == pytest.approx(0.0)
    assert envs.normalised_score(110.0, 10.0, 110.0) == pytest.approx(100.0)
    assert envs.normalised_score(60.0, 10.0, 110.0) == pytest.approx(50.0)
    assert envs.normalised_score(-40.0, 10.0, 110.0) == pytest.approx(-50.0)
    np.testing.assert_allclose(envs.normalised_score([10.0, 160.0], 10.0, 110.0), [0.0, 150.0])


def test_negative_returns_like_pendulum():
    # Pendulum: random about -1225, expert about -150: a return of -500 is well above half way.
    s = envs.normalised_score(-500.0, -1225.0, -150.0)
    assert s == pytest.approx(100 * 725 / 1075)


def test_degenerate_references_refused():
    with pytest.raises(ValueError):
        envs.normalised_score(1.0, 5.0, 5.0)


def test_references_roundtrip_and_missing(tmp_path):
    p = tmp_path / "refs.json"
    envs.save_reference("Hopper-v5", "random", envs.episode_stats([1.0, 3.0]), p)
    envs.save_reference("Hopper-v5", "expert", envs.episode_stats([100.0, 102.0]), p)
    refs = json.loads(p.read_text())
    assert refs["Hopper-v5"]["random"]["std"] == pytest.approx(1.0)
    assert envs.references_for("Hopper-v5", refs) == (2.0, 101.0)
    with pytest.raises(KeyError, match="no normalisation references for Walker2d-v5"):
        envs.references_for("Walker2d-v5", refs)


def test_env_names():
    assert envs.resolve("hopper") == "Hopper-v5"
    assert envs.resolve("halfcheetah-v5") == "HalfCheetah-v5"
    with pytest.raises(ValueError):
        envs.resolve("ant")


def test_committed_references_are_consistent():
    refs = envs.load_references()
    for env_id, e in refs.items():
        assert env_id in envs.ENVS
        if "random" in e and "expert" in e:
            assert e["expert"]["mean"] > e["random"]["mean"], env_id
            assert e["random"]["episodes"] == 10 and e["expert"]["episodes"] == 10


def test_medium_checkpoint_is_a_third_of_the_way_from_random_to_expert():
    from eval.train_expert import pick_medium

    recs = [{"step": s, "return_mean": r} for s, r in [(20_000, 300.0), (40_000, 1100.0), (60_000, 1250.0),
                                                        (80_000, 2600.0), (100_000, 3400.0)]]
    # random 20, expert 3400: the target is 20 + 3380 / 3 = 1146.7
    assert pick_medium(recs, 20.0, 3400.0)["step"] == 40_000
    # negative returns (HalfCheetah's random policy): target -300 + 3300 / 3 = 800
    assert pick_medium(recs, -300.0, 3000.0)["step"] == 40_000


def test_a_record_is_normalised_by_the_expert_it_was_trained_under():
    from eval.report_tables import cell_scores, earlier_experts

    refs = {"Hopper-v5": {"random": {"mean": 0.0}, "expert": {"mean": 2000.0}}}
    old = {"env": "Hopper-v5", "returns": [500.0], "references": {"random": 0.0, "expert": 1000.0}}
    current = {"env": "Hopper-v5", "returns": [500.0], "references": {"random": 0.0, "expert": 2000.0}}
    unlabelled = {"env": "Hopper-v5", "returns": [500.0]}
    assert cell_scores(old, refs)[0][0] == 50.0  # its own expert, not the later one
    assert cell_scores(current, refs)[0][0] == cell_scores(unlabelled, refs)[0][0] == 25.0
    assert earlier_experts([old, current, unlabelled], refs) == {"Hopper-v5": [1000.0]}
