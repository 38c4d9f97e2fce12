"""Learning curves: the reading rule, and one tiny curve end to end with resume."""

from __future__ import annotations

from eval import curves


def point(n, score, seed=0):
    return {"n_updates": n, "score": score, "seed": seed}


def test_the_plateau_is_the_highest_mean_on_three_seeds_not_the_first_near_it():
    pts = [point(n, s, seed) for n, scores in ((10, (10, 20, 30)), (20, (70, 90, 80)), (40, (100, 95, 99)))
           for seed, s in enumerate(scores)]
    assert curves.mean_curve(pts) == {10: 20.0, 20: 80.0, 40: 98.0}
    assert curves.plateau_at(pts) == 40  # the 80 % rule would have said 20
    # A count on fewer seeds is not read, however high: 200 updates on one seed.
    assert curves.plateau_at(pts + [point(80, 120, 0)]) == 40
    assert curves.plateau_at(pts, min_seeds=4) is None
    # A curve that rises and falls: the plateau is its highest mean.
    assert curves.plateau_at([point(n, s, seed) for seed in range(3) for n, s in ((10, 50), (20, 100), (40, 60))]) == 20


def test_a_curve_highest_at_its_largest_count_is_still_rising():
    three = lambda *ns: [point(n, s, seed) for seed in range(3) for n, s in ns]
    assert curves.still_rising(three((10, 10), (20, 30), (40, 90)))
    assert not curves.still_rising(three((10, 10), (20, 95), (40, 90)))
    assert not curves.still_rising(three((10, 50)))
    # The largest count on one seed only does not make the curve "still rising" or not.
    assert curves.still_rising(three((10, 10), (20, 30)) + [point(40, 5, 0)])


def test_a_curve_under_the_learnt_level_did_not_learn():
    assert curves.plateau_at([point(n, s, seed) for seed in range(3) for n, s in ((10, 5.0), (20, 12.0))]) is None
    assert curves.plateau_at([]) is None
    assert curves.plateau_at([point(10, None, seed) for seed in range(3)]) is None


def test_seeds_in_modes_far_apart_are_named_as_split():
    # Hopper's TD3+BC at 5k: two seeds near 36, the rest near 96; at 1k the seeds spread evenly.
    pts = [point(5000, s, seed) for seed, s in enumerate((94.8, 97.1, 36.5, 96.7, 36.7))]
    pts += [point(1000, s, seed) for seed, s in enumerate((35.3, 50.0, 62.0, 76.8, 43.9))]
    split = curves.split_seeds(pts)
    assert list(split) == [5000]
    assert curves.modes_text(split[5000]) == "36.6 ×2 / 96.2 ×3"
    assert curves.modes([1.0, 40.0, 41.0, 75.0], gap=30) == [[1.0], [40.0, 41.0], [75.0]]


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


def test_a_curve_without_flipped_episodes_is_kept_apart_from_the_whole_files(tmp_path):
    results = tmp_path / "curves.jsonl"
    base = ["--env", "pendulum", "--victims", "bc", "--seeds", "0", "--counts", "20", "--profile", "tiny",
            "--episodes", "1", "--results", str(results), "--one", "bc:0"]
    assert curves.main(base) == 0
    assert curves.main(base + ["--without-flipped"]) == 0  # not "already recorded": another curve
    pts = curves.read_results(results)
    assert [p["data"] for p in pts] == [curves.WHOLE, curves.WITHOUT_FLIPPED]
    # Pendulum's observation 1 is sin θ, never beyond 1.5: nothing dropped, the same training.
    assert [p["episodes_dropped"] for p in pts] == [0, 0]
    assert pts[0]["returns"] == pts[1]["returns"]
    assert {curves.series_key(p) for p in pts} == {("Pendulum-v1", "bc", "tiny", curves.WHOLE),
                                                   ("Pendulum-v1", "bc", "tiny", curves.WITHOUT_FLIPPED)}
