"""Learning curves: the reading rule, and one tiny curve end to end with resume."""

from __future__ import annotations

from eval import curves


def point(n, score, seed=0):
    return {"n_updates": n, "score": score, "seed": seed}


def test_updates_at_is_the_first_count_at_80_percent_of_the_plateau():
    pts = [point(10, 10, 0), point(10, 20, 1), point(20, 70, 0), point(20, 90, 1), point(40, 100, 0), point(40, 100, 1)]
    assert curves.mean_curve(pts) == {10: 15.0, 20: 80.0, 40: 100.0}
    assert curves.updates_at(pts) == 20
    assert curves.updates_at(pts, fraction=0.9) == 40
    # A curve that rises and falls: the plateau is its highest mean.
    assert curves.updates_at([point(10, 50), point(20, 100), point(40, 60)]) == 20


def test_a_curve_highest_at_its_largest_count_is_still_rising():
    assert curves.still_rising([point(10, 10), point(20, 30), point(40, 90)])
    assert not curves.still_rising([point(10, 10), point(20, 95), point(40, 90)])
    assert not curves.still_rising([point(10, 50)])


def test_a_curve_under_the_learnt_level_did_not_learn():
    assert curves.updates_at([point(10, 5.0), point(20, 12.0)]) is None
    assert curves.updates_at([]) is None
    assert curves.updates_at([point(10, None)]) is None


def test_tiny_pendulum_curve_records_each_count_and_resumes(tmp_path, capsys):
    results = tmp_path / "curves.jsonl"
    args = ["--env", "pendulum", "--victims", "bc", "--seeds", "0", "--counts", "20", "40",
            "--profile", "tiny", "--episodes", "1", "--results", str(results), "--one", "bc:0"]
    assert curves.main(args) == 0
    pts = curves.read_results(results)
    assert [p["n_updates"] for p in pts] == [20, 40]
    assert all(len(p["returns"]) == 1 and p["counts"] == [20, 40] and p["profile"] == "tiny" for p in pts)
    assert pts[0]["dataset"].startswith("cache:datasets/Pendulum-v1-medium-expert-1k")
    assert curves.main(args) == 0  # resume: nothing new
    assert len(curves.read_results(results)) == 2
    assert "curve already recorded" in capsys.readouterr().out
