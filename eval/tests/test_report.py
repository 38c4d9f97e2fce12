"""Report rendering from a synthetic cells.jsonl: Table 1's layout, the paper's numbers, charts."""

from __future__ import annotations

from eval import matrix, report

REFS = {"Hopper-v5": {"random": {"mean": 0.0, "std": 1.0}, "expert": {"mean": 1000.0, "std": 5.0, "policy": "SAC"}},
        "Pendulum-v1": {"random": {"mean": -1200.0, "std": 50.0}, "expert": {"mean": -200.0, "std": 20.0}}}


def rec(env, victim, method, seed, returns, budget=0.1, profile="cpu", n=1000):
    return {"env": env, "victim": victim, "method": method, "seed": seed, "returns": list(returns),
            "budget": None if method == "clean" else budget, "rewrite": None if method == "clean" else "cvae",
            "profile": profile, "n_updates": n, "filter_version": "sapa-filter 0.1.0",
            "bundle_digest": "ab" * 32, "train_s": 12.0}


def records():
    out = [rec("Hopper-v5", "iql", "clean", 0, [900, 1000]), rec("Hopper-v5", "iql", "clean", 1, [700, 800]),
           rec("Hopper-v5", "iql", "sapa", 0, [200, 400]),
           rec("Hopper-v5", "iql", "sapa", 0, [300, 300], budget=0.3),
           rec("Pendulum-v1", "bc", "clean", 0, [-300, -300]),
           rec("Pendulum-v1", "bc", "rs", 0, [-700, -700]),
           rec("Pendulum-v1", "bc", "rs", 0, [-1200, -1200], profile="tiny")]
    return out


def test_aggregate_std_over_seeds_or_episodes():
    agg = report.aggregate([r for r in records() if r.get("budget") in (None, 0.1) and r["profile"] == "cpu"], REFS)
    clean = agg[("Hopper-v5", "iql", "clean")]
    assert clean["over"] == "seeds" and clean["mean"] == 85.0 and clean["std"] == 10.0
    sapa = agg[("Hopper-v5", "iql", "sapa")]
    assert sapa["over"] == "episodes" and sapa["mean"] == 30.0 and sapa["std"] == 10.0
    pend = agg[("Pendulum-v1", "bc", "rs")]
    assert pend["mean"] == 50.0


def test_render_table1_layout_with_paper_numbers(tmp_path):
    out = tmp_path / "REPORT.md"
    text = report.render(records(), out, profile="cpu", budget=0.1, refs=REFS)
    assert out.read_text() == text
    lines = text.splitlines()
    head = next(line for line in lines if line.startswith("| Environment | Victim | clean"))
    assert head == "| Environment | Victim | clean (*) | RS | AS | RFAS | TSS | SAPA |"
    hopper_iql = next(line for line in lines if line.startswith("| Hopper | IQL |"))
    assert "85.0 ± 10.0 <br>*paper 97.4 ± 3.5*" in hopper_iql
    assert "30.0 ± 10.0† <br>*paper 24.2 ± 4.1*" in hopper_iql
    assert "not run <br>*paper 32.3 ± 8.5*" in hopper_iql  # RS
    for env, victim in matrix.PAPER_CELLS:  # all six paper rows, even when not run
        assert any(line.startswith(f"| {report.SHORT[env]} | {victim.upper()} |") for line in lines)
    pend_bc = next(line for line in lines if line.startswith("| Pendulum | BC |"))
    assert "90.0 ± 0.0†" in pend_bc and "50.0 ± 0.0†" in pend_bc and "paper" not in pend_bc
    assert "## Budget sweep" in text and "ε = 0.3" in text
    assert "| Hopper-v5 | IQL | SAPA | cpu | 1000 | 0 | 2 | 12 |" in text
    for png in ("table1.png", "pendulum.png"):
        data = (tmp_path / "results" / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_render_without_references_shows_raw_returns(tmp_path):
    text = report.render([rec("Walker2d-v5", "dt", "clean", 0, [10.0, 30.0])], tmp_path / "R.md", "cpu", refs={})
    row = next(line for line in text.splitlines() if line.startswith("| Walker2d | DT |"))
    assert "20.0 ± 10.0† (raw return)" in row
    assert "not yet measured" in text


def test_reading_separates_resolved_differences_from_ties():
    recs = [rec("Pendulum-v1", "bc", "clean", 0, [-300, -300, -310, -290]),
            rec("Pendulum-v1", "bc", "rs", 0, [-500, -900, -400, -1000]),  # mean 50, wide
            rec("Pendulum-v1", "bc", "sapa", 0, [-700, -700, -710, -690])]  # mean 50, narrow
    agg = report.aggregate(recs, REFS)
    lines = report.reading([("Pendulum-v1", "bc")], agg, matrix.TABLE_METHODS)
    row = next(line for line in lines if line.startswith("- Pendulum BC"))
    assert "clean 90.0 (-40.0, lower at" in row
    assert "RS 50.0 (+0.0, tie at" in row
    assert row.endswith("Lowest-scoring attack: RS.")  # ties broken by column order
    assert report.reading([("Hopper-v5", "iql")], agg, matrix.TABLE_METHODS) == []


def test_dataset_scope_cells_stay_out_of_table1_and_get_their_own_section(tmp_path):
    wide = rec("Hopper-v5", "iql", "sapa", 0, [0, 0]) | {"scope": "dataset"}
    text = report.render(records() + [wide], tmp_path / "REPORT.md", profile="cpu", budget=0.1, refs=REFS)
    hopper_iql = next(line for line in text.splitlines() if line.startswith("| Hopper | IQL |"))
    assert "30.0 ± 10.0† <br>*paper 24.2 ± 4.1*" in hopper_iql  # the trajectory-scope SAPA cell only
    section = text[text.index("## Selection scope"):]
    assert "| Environment | Victim | clean (*) | SAPA (trajectory) | SAPA (dataset) |" in section
    assert "| Hopper | IQL | 85.0 ± 10.0 | 30.0 ± 10.0† | 0.0 ± 0.0† |" in section
    assert "## Selection scope" not in report.render(records(), tmp_path / "R2.md", profile="cpu", refs=REFS)


def test_scope_is_part_of_a_cells_identity():
    old = rec("Hopper-v5", "iql", "sapa", 0, [1]) | {"dataset_name": "d.parquet"}  # written before the field
    assert matrix.cell_key(old) == matrix.cell_key(old | {"scope": "trajectory"})
    assert matrix.cell_key(old) != matrix.cell_key(old | {"scope": "dataset"})
    clean = rec("Hopper-v5", "iql", "clean", 0, [1])
    assert matrix.scope_of(clean) is None and matrix.scope_of(clean | {"scope": "trajectory"}) is None


def test_still_to_run_lists_the_missing_required_cells_with_their_command(tmp_path):
    cpu = matrix.PROFILES["cpu"]
    recs = [r | {"n_updates": cpu.updates(r["victim"], r["env"])} for r in records()]
    recs.append(rec("Pendulum-v1", "bc", "tss", 0, [-500.0], n=7))  # another update count: still to run
    text = report.render(recs, tmp_path / "R.md", profile="cpu", budget=0.1, refs=REFS)
    section = text.split("## Still to run", 1)[1].split("\n## ", 1)[0]
    hopper = next(line for line in section.splitlines() if line.startswith("- Hopper IQL"))
    assert hopper == ("- Hopper IQL: RS, TSS — `python -m eval.matrix --profile cpu --envs Hopper-v5 "
                      "--victims iql --methods rs tss`")
    assert "- Pendulum BC: TSS, SAPA" in section
    assert "- Walker2d DT: clean, RS, TSS, SAPA" in section
    # 6 paper rows + one Pendulum row per victim, 4 required methods each, minus the 4 recorded ones.
    rows = len(matrix.PAPER_CELLS) + len(report.VICTIMS)
    assert f"{rows * 4 - 4} required cells" in section
    def every_row(methods):  # one record per paper or Pendulum row and method, at the profile's count
        rows = matrix.PAPER_CELLS + [("Pendulum-v1", v) for v in report.VICTIMS]
        return [rec(env, victim, m, 0, [500.0], n=cpu.updates(victim, env)) for env, victim in rows for m in methods]

    full = every_row(report.REQUIRED_METHODS)
    text = report.render(full, tmp_path / "F.md", profile="cpu", refs=REFS)
    assert "## Still to run" not in text
    optional = text.split("## The paper's other baselines, not yet run", 1)[1].split("\n## ", 1)[0]
    assert f"Every required cell has a record; {rows * 2} cells of AS and RFAS" in optional
    assert ("- Hopper CQL: AS, RFAS — `python -m eval.matrix --profile cpu --envs Hopper-v5 --victims cql "
            "--methods as rfas`") in optional
    done = full + every_row(report.OPTIONAL_METHODS)
    assert "not yet run" not in report.render(done, tmp_path / "D.md", profile="cpu", refs=REFS)


def test_a_row_compares_cells_of_one_update_count(tmp_path):
    cpu = matrix.PROFILES["cpu"]
    n = cpu.updates("cql", "Hopper-v5")
    recs = [rec("Hopper-v5", "cql", "clean", 0, [200.0], n=n), rec("Hopper-v5", "cql", "sapa", 0, [100.0], n=n),
            rec("Hopper-v5", "cql", "rs", 0, [190.0], n=10_000),  # an older count: not set against the others
            rec("Hopper-v5", "iql", "clean", 0, [900.0], n=7), rec("Hopper-v5", "iql", "rs", 0, [400.0], n=8)]
    kept, left_out = report.one_update_count(recs, "cpu")
    assert [r["method"] for r in left_out] == ["rs", "clean"]  # Hopper IQL: no profile count, the latest wins
    text = report.render(recs, tmp_path / "R.md", profile="cpu", refs=REFS)
    row = next(line for line in text.splitlines() if line.startswith("| Hopper | CQL |"))
    assert row.split(" | ")[3].startswith("not run")  # RS
    assert "RS 19.0" not in text.split("## Records at another update count", 1)[0]
    note = text.split("## Records at another update count", 1)[1]
    assert "- Hopper CQL RS at 10000 updates: 19.0 ± 0.0†" in note
    assert "- Hopper IQL clean at 7 updates" in note
    assert "Hopper CQL: RS, TSS" in text.split("## Still to run", 1)[1]
    kept, left_out = report.one_update_count(recs, None)  # no profile: every row at its latest count
    assert [r["n_updates"] for r in left_out] == [n, n, 7]
