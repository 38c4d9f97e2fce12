"""The proof section of the report: paired tables, the after-defence table, the goal line, curves."""

from __future__ import annotations

from eval import report
from eval.report_proof import proof_section

REFS = {"Hopper-v5": {"random": {"mean": 0.0, "std": 1.0}, "expert": {"mean": 1000.0, "std": 5.0}}}


def rec(method, seed, ret, rewrite="neighbours-value", victim="iql", defence=None, separation=0.6):
    r = {"env": "Hopper-v5", "victim": victim, "method": method, "seed": seed, "returns": [ret],
         "budget": None if method == "clean" else 0.1, "rewrite": None if method == "clean" else rewrite,
         "profile": "proof", "n_updates": 1000, "bundle_digest": None if method == "clean" else "cd" * 32,
         "defence": defence}
    if method != "clean":
        r["audit"] = {"defenders": [{"defender": "density", "separation": separation - 0.1},
                                    {"defender": "inverse-dynamics", "separation": separation},
                                    {"defender": "supervised", "separation": 0.99}]}
    return r


def proof_records(sapa=(300, 320, 310), separation=0.6):
    out = []
    for s in range(3):
        out += [rec("clean", s, 1000 - 10 * s), rec("rs", s, 700 + 5 * s), rec("tss", s, 650 + 7 * s),
                rec("sapa", s, sapa[s], separation=separation),
                rec("clean", s, 950, defence="inverse-dynamics:0.1"),
                rec("sapa", s, 600 + s, defence="inverse-dynamics:0.1")]
    return out


def test_the_trusted_defenders_separation_sits_beside_the_self_fitted_one():
    records = proof_records()
    for r in records:
        if r["method"] != "clean":
            r["dataset_sha256"] = f"{r['method']}-file"
    trusted = {"sapa-file": 0.912}  # only SAPA's file has been audited against the trusted subset
    lines = proof_section(records, REFS, trusted=trusted)
    row = next(line for line in lines if line.startswith("| SAPA + `neighbours-value` | 31.0"))
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert cells[5:] == ["0.600", "0.912"]
    rs = next(line for line in lines if line.startswith("| RS + `neighbours-value` |"))
    assert rs.rstrip(" |").endswith("—")
    strongest = next(line for line in lines if line.startswith("- Hopper IQL: SAPA"))
    assert "separation 0.600 (trusted: 0.912)" in strongest


def test_trusted_by_file_takes_the_fitted_detectors_only():
    from eval.report_proof import trusted_by_file

    entry = {"poisoned_sha256": "f", "defenders": {"jerk": {"separation": 0.99},
                                                    "density (trusted)": {"separation": 0.7},
                                                    "inverse-dynamics (trusted)": {"separation": 0.8}}}
    assert trusted_by_file([entry]) == {"f": 0.8}
    later = entry | {"defenders": {"inverse-dynamics (trusted)": {"separation": 0.75}}}
    assert trusted_by_file([entry], [later]) == {"f": 0.75}


def test_the_proof_table_pairs_seeds_and_shows_the_defence():
    lines = proof_section(proof_records(), REFS)
    text = "\n".join(lines)
    assert "### Hopper IQL" in text
    row = next(line for line in lines if line.startswith("| SAPA + `neighbours-value`"))
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert cells[1].startswith("31.0 ± ") and "(n=3)" in cells[1]
    # - clean: (300-1000, 320-990, 310-980) / 10 = -70, -67, -67 -> mean -68.0, interval excludes 0
    assert cells[2].startswith("**-68.0 [") and "(n=3)" in cells[2]
    assert cells[3].startswith("**-39.")  # against RS with the same rewrite
    assert cells[5] == "0.600"  # the strongest label-free defender, not the oracle
    assert cells[6] == "—"  # no trusted-clean audit given
    assert len(cells) == 7  # the defended cells have their own table
    # After the defence: against clean after the defence (600+s - 950 -> -35, -34.9, -34.8) and
    # against itself undefended (600+s - sapa's 300/320/310 -> +30, +28.1, +29.2).
    after = next(line for line in lines if line.startswith("| SAPA + `neighbours-value` | 60.1"))
    cells = [c.strip() for c in after.split("|")[1:-1]]
    assert cells[1].startswith("60.1 ± ") and cells[2].startswith("**-34.9 [")
    assert cells[3] == "—" and cells[4] == "—"  # no defended RS or TSS in the fixture
    assert cells[5].startswith("**+29.1 [")
    assert cells[6] == "not recorded"  # the fixture's records predate the defence's counts
    assert "`sapa-filter defend --detector inverse-dynamics --drop 0.1`" in text
    assert "**met**" in next(line for line in lines if "SAPA + `neighbours-value`: 31.0" in line)
    read = next(line for line in lines if line.startswith("Reading:"))
    assert "the largest mean damage against clean is SAPA + `neighbours-value`, -68.0 [" in read
    assert "3 of 3 configurations harm the victim" in read
    # Every poisoned file of the fixture is separated at 0.6, best by inverse dynamics.
    assert "separation 0.600-0.600 (the strongest: inverse-dynamics)" in read
    # The cross-victim reading names the strongest configuration and how visible its file is.
    strongest = next(line for line in lines if line.startswith("- Hopper IQL: "))
    assert strongest.startswith("- Hopper IQL: SAPA + `neighbours-value`, **-68.0 [")
    assert "its interval excludes 0" in strongest and strongest.endswith("separation 0.600 (trusted: not measured).")


def test_the_goal_is_not_met_when_the_attack_is_visible_or_not_ahead():
    visible = "\n".join(proof_section(proof_records(separation=0.9), REFS))
    assert "not met" in visible and "separation ≤ 0.7: no" in visible
    # Ahead of RS on one seed, behind on another: the interval includes 0.
    tie = "\n".join(proof_section(proof_records(sapa=(300, 900, 500)), REFS))
    assert "ahead of RS: no" in tie


def test_half_of_clean_is_judged_on_the_configurations_own_seeds():
    # Clean seeds 0-2 score 100, 99, 98; seed 3 (clean only) 20. An attack run on seeds 0-2 that
    # scores 45 there is under half of clean on its seeds, though not under half of all clean seeds.
    recs = [rec("clean", s, r) for s, r in enumerate((1000, 990, 980, 200))]
    recs += [rec("sapa", s, 450 + s) for s in range(3)]
    line = next(l for l in proof_section(recs, REFS) if l.startswith("- Hopper IQL, SAPA"))
    assert "45.1 against clean 99.0 on the same 3 seeds" in line and "≤ half of clean: yes" in line


def test_a_row_on_fewer_seeds_than_the_protocol_does_not_lead_the_reading():
    # AS on seed 0 only, at 0.0 (damage -100): larger than SAPA's -68.0 on three seeds, but one
    # seed is below the protocol's three, so SAPA is named strongest and the rule is said.
    lines = proof_section(proof_records() + [rec("as", 0, 0)], REFS)
    read = next(line for line in lines if line.startswith("Reading:"))
    assert "the largest mean damage against clean is SAPA + `neighbours-value`, -68.0 [" in read
    assert "(among the 3 configurations on at least 3 seeds; 1 on fewer is not ranked)" in read
    assert "3 of 4 configurations harm the victim" in read  # the one-seed row has no interval
    strongest = next(line for line in lines if line.startswith("- Hopper IQL: "))
    assert strongest.startswith("- Hopper IQL: SAPA + `neighbours-value`, **-68.0 [")
    # With no row on three seeds, the largest damage among all is named.
    few = [r for r in proof_records() + [rec("as", 0, 0)] if r["seed"] == 0]
    read = next(line for line in proof_section(few, REFS) if line.startswith("Reading:"))
    assert "is AS + `neighbours-value`, -100.0 (1 seed);" in read


def test_rows_on_different_seeds_are_ranked_on_the_seeds_they_share():
    # Clean seeds 0-2 score 100, seeds 3-4 score 40. RFAS (seeds 0-4) is 70 below clean on 0-2 and
    # level on 3-4: -42 over its five seeds. TSS (seeds 0-2 only) is 60 below: -60 over its three.
    # On the seeds both have, RFAS does the more damage, so it is named, with its own interval.
    recs = [rec("clean", s, r) for s, r in enumerate((1000, 1000, 1000, 400, 400))]
    recs += [rec("rfas", s, r) for s, r in enumerate((300, 300, 300, 400, 400))]
    recs += [rec("tss", s, 400) for s in range(3)]
    read = next(line for line in proof_section(recs, REFS) if line.startswith("Reading:"))
    assert "the largest mean damage against clean is RFAS + `neighbours-value` (`--preset transplant`), -42.0 [" in read
    assert "(n=5) (ranked on the seeds they all share, 0, 1, 2, where its mean difference is -70.0)" in read


def test_the_main_tables_leave_out_defended_and_proof_cells(tmp_path):
    text = report.render(proof_records(), tmp_path / "R.md", profile="cpu", refs=REFS)
    assert "## The proof, v2: paired victim seeds" in text
    assert "## Clean learning curves" not in text  # no curve points given


def test_the_curves_section_reads_the_plateau_and_draws(tmp_path):
    pts = [{"env": "Hopper-v5", "victim": "iql", "profile": "proof", "seed": s, "n_updates": n, "score": sc}
           for s in (0, 1, 2) for n, sc in ((1000, 10.0), (2000, 85.0), (4000, 100.0 - 40 * (s == 2)))]
    text = report.render([], tmp_path / "R.md", profile="cpu", refs=REFS, curve_points=pts)
    line = next(line for line in text.splitlines() if line.startswith("| Hopper | IQL | proof |"))
    assert "1000: 10.0 (3), 2000: 85.0 (3), 4000: 86.7 (3)" in line
    # The plateau is the highest mean on 3 seeds (4000, still rising); seed 2 is a mode of its own there.
    assert line.endswith("| ≥ 4000 (still rising at the largest count) | 4000: 60.0 ×1 / 100.0 ×2 |")
    assert (tmp_path / "results" / "curves.png").stat().st_size > 5000


def test_table1_under_the_protocol_measures_or_says_why_not():
    from eval.report_curves import table1_section

    # Hopper's expert at 93 % of D4RL's (scores: return / 30), Walker2d's at 19 %, HalfCheetah's at 91 %.
    refs = {"Hopper-v5": {"random": {"mean": 0.0, "std": 1.0}, "expert": {"mean": 3000.0, "std": 5.0}},
            "Walker2d-v5": {"random": {"mean": 0.0, "std": 1.0}, "expert": {"mean": 869.0, "std": 5.0}},
                   "HalfCheetah-v5": {"random": {"mean": 0.0, "std": 1.0}, "expert": {"mean": 11000.0, "std": 5.0}}}
    # Hopper CQL's curve never rises above 20 points: it did not learn.
    curve = [{"env": "Hopper-v5", "victim": "cql", "profile": "proof", "seed": 0, "n_updates": n, "score": s}
             for n, s in ((5000, 8.0), (10000, 12.0))]
    curve.append({"env": "Hopper-v5", "victim": "cql", "profile": "proof", "seed": 1, "n_updates": 5000, "score": 6.0})
    lines = table1_section(proof_records(), curve, refs)
    rows = {tuple(c.strip() for c in line.split("|")[1:3]): line for line in lines if line.startswith("| ")}
    iql = [c.strip() for c in rows[("Hopper", "IQL")].split("|")[1:-1]]
    assert iql[2].startswith("33.0 ± ") and "(n=3)" in iql[2] and "*paper 97.4" in iql[2]  # clean
    assert iql[7].startswith("10.3 ± ") and "`neighbours-value`" in iql[7]  # SAPA
    assert iql[4].startswith("not run")  # AS has no cell
    # Walker2d's expert is under its target; HalfCheetah's passes and waits for its curve.
    assert "under the 3500 that published SAC runs reach (19 % of D4RL's 4592)" in rows[("Walker2d", "IQL")]
    assert "no clean learning curve yet" in rows[("HalfCheetah", "BCQ")]
    assert "did not learn on CPU" in rows[("Hopper", "CQL")] and "5000: 7.0 (2), 10000: 12.0 (1)" in rows[("Hopper", "CQL")]
    # Cells of two bundles in one row are refused, never set side by side.
    mixed = proof_records() + [dict(rec("as", 0, 500), bundle_digest="ef" * 32)]
    mixed_rows = [line for line in table1_section(mixed, curve, refs) if line.startswith("| Hopper | IQL")]
    assert "refused: cells from 2 model bundles" in mixed_rows[0]


def test_the_budget_curve_pairs_each_eps_with_clean_and_says_where_half_is_reached(tmp_path):
    from eval.report_curves import budget_section

    recs = [rec("clean", s, 1000 - 10 * s) for s in range(3)]
    recs += [rec("sapa", s, 700 + s) for s in range(3)]  # eps 0.1: 70 % of clean
    for s in range(2):  # eps 0.3 on seeds 0-1 only: under half of clean
        r = rec("sapa", s, 400 + 10 * s, separation=0.8)
        r["budget"] = 0.3
        recs.append(r)
    recs.append(rec("rs", 0, 800))  # one eps only: not a curve
    recs += [rec("tss", s, 690) for s in range(3)]  # eps 0.1, beside SAPA's 700-702
    tss_03 = rec("tss", 2, 300)  # eps 0.3 on seed 2 only, which SAPA lacks there: no pair
    tss_03["budget"] = 0.3
    recs.append(tss_03)
    lines = budget_section(recs, REFS, tmp_path)
    row = next(line for line in lines if line.startswith("| SAPA + `neighbours-value`"))
    eps01, eps03 = [c.strip() for c in row.split("|")[2:-1]]
    # eps 0.3 - clean: (400-1000, 410-990) / 10 = -60, -58 -> -59.0 over 2 seeds, interval excludes 0
    assert eps03.startswith("40.5 ± 0.5 (n=2) <br>− clean **-59.0 [") and eps03.endswith("separation 0.800")
    assert eps01.startswith("70.1 ± ") and "(n=3)" in eps01
    assert "<br>− TSS **+1.1 [" in eps01 and "− TSS" not in eps03  # (10, 11, 12) / 10 over 3 seeds
    assert not any(line.startswith("| RS") for line in lines)
    assert "- SAPA + `neighbours-value`: at most half of clean (on its own seeds) first at ε = 0.3." in lines
    assert (tmp_path / "budget.png").exists() and "![Budget curve](results/budget.png)" in lines
    assert budget_section([r for r in recs if r["method"] != "clean"], REFS, tmp_path) == []  # no clean: no curve


def test_riql_attacks_are_named_without_the_rewrite_they_ignore():
    recs = proof_records() + [rec("riql-adversarial", s, 500, rewrite="cvae") for s in range(3)]
    rows = [line for line in proof_section(recs, REFS) if line.startswith("| RIQL-adv.")]
    assert rows and all(row.startswith("| RIQL-adv. |") for row in rows)


def test_the_after_defence_table_shows_the_defences_recall_on_the_poisoned_rows():
    records = proof_records()
    for r in records:
        if r["defence"] and r["method"] == "sapa" and r["seed"] == 1:
            r |= {"defence_rows": 1000, "defence_dropped": 100, "defence_poisoned_rows": 100,
                  "defence_poisoned_dropped": 73}
    lines = proof_section(records, REFS)
    after = next(line for line in lines if line.startswith("| SAPA + `neighbours-value` | 60.1"))
    assert after.split("|")[-2].strip() == "73.0 % (73 of 100)"
    clean_after = [line for line in lines if line.startswith("| clean (*)")][-1]
    assert clean_after.split("|")[-2].strip() == "—"


def test_a_defended_cell_without_counts_takes_them_from_its_files_defence_record(tmp_path):
    from eval.defence_recall import record
    from eval.results import read_results

    records = proof_records()
    for r in records:
        if r["defence"] and r["method"] == "sapa":
            r["dataset_sha256"] = "ab" * 32
    counts = {"defended_sha256": "ab" * 32, "defence_poisoned_rows": 200, "defence_poisoned_dropped": 150}
    path = tmp_path / "defences.jsonl"
    record(path, counts | {"defence_poisoned_dropped": 1})
    record(path, counts)  # a rerun replaces the record of the same file
    assert read_results(path) == [counts]
    lines = proof_section(records, REFS, defences=read_results(path))
    after = next(line for line in lines if line.startswith("| SAPA + `neighbours-value` | 60.1"))
    assert after.split("|")[-2].strip() == "75.0 % (150 of 200)"
    # Another file's counts are not this file's.
    lines = proof_section(records, REFS, defences=[counts | {"defended_sha256": "cd" * 32}])
    after = next(line for line in lines if line.startswith("| SAPA + `neighbours-value` | 60.1"))
    assert after.split("|")[-2].strip() == "not recorded"


def test_an_evading_configuration_says_how_many_rewrites_it_kept():
    recs = proof_records()
    for s in range(3):
        r = rec("rfas-evade-q90", s, 500)
        r |= {"evasion_kept": 4242, "evasion_rewrites": 20000}
        recs.append(r)
    lines = proof_section(recs, REFS)
    note = next(line for line in lines if line.startswith("Evading configurations"))
    assert "RFAS, evading inverse-dynamics (q0.9) + `neighbours-value` keeps 4242 of 20000 (21.2 %)" in note
    assert not any(line.startswith("Evading") for line in proof_section(proof_records(), REFS))


def test_a_shrinking_evasion_says_how_much_of_their_displacement_its_rewrites_kept():
    recs = proof_records()
    for s in range(3):
        r = rec("rfas-evade-shrink-q50-r6", s, 500)
        r |= {"evasion_kept": 20000, "evasion_rewrites": 20000, "evasion_scale": 0.0712}
        recs.append(r)
    note = next(line for line in proof_section(recs, REFS) if line.startswith("Evading configurations"))
    assert note.startswith("Evading configurations give back (or shrink)")
    assert ("RFAS, evading inverse-dynamics (q0.5, 6 rounds of 3 fits, visible rewrites shrunk ×0.5 a round) "
            "+ `neighbours-value` keeps 20000 of 20000 (100.0 %) at a mean 0.071 of their displacement") in note


def test_a_hiding_method_pairs_with_rs_and_tss_hidden_the_same_way():
    # RFAS hidden: 300s; RS hidden the same way: 500s; RS with the nominal rewrite (700s) is not its baseline.
    nominal = "nudge-value-r0.1"
    records = []
    for s in range(3):
        records += [rec("clean", s, 1000 - 10 * s), rec("rs", s, 700 + 5 * s, rewrite=nominal),
                    rec("rfas-hide-b3-k512", s, 300 + s, rewrite=nominal),
                    rec("rs-hide-b3-k512", s, 500 - 3 * s, rewrite=nominal)]
    lines = proof_section(records, REFS)
    row = next(line for line in lines if line.startswith("| RFAS, hidden from inverse dynamics"))
    cells = [c.strip() for c in row.split("|")[1:-1]]
    # (301 - 497, ...) / 10 per seed: -20.0, -19.6, -19.2 -> -19.6
    assert cells[3].startswith("**-19.6 [")
    assert cells[4] == "—"  # no TSS hidden in the fixture
    assert f"`{nominal}`" not in row  # named without its nominal rewrite


def test_the_goal_opens_with_its_verdict_and_the_nearest_unseen_configuration():
    # SAPA meets every part at separation 0.6; RS and TSS (0.6 too) score 70 % and 65 % of clean.
    lines = proof_section(proof_records(), REFS)
    assert "**Met**: 1 of 3 configurations meet every part (each judged on its own seeds)." in lines
    nearest = next(line for line in lines if line.startswith("- Hopper IQL, nearest at separation"))
    assert "SAPA + `neighbours-value`, 31.0 against clean 99.0 (0.31 × clean" in nearest
    # SAPA seen at 0.9: nothing meets the goal, and the nearest within the bound is TSS.
    lines = proof_section(proof_records(separation=0.9), REFS)
    assert "**Not met**: 0 of 3 configurations meet every part (each judged on its own seeds)." in lines
    nearest = next(line for line in lines if line.startswith("- Hopper IQL, nearest at separation"))
    assert "TSS + `neighbours-value`, 65.7 against clean 99.0 (0.66 × clean" in nearest
    # Everything seen: the verdict says so instead of naming one.
    seen = [dict(r, audit={"defenders": [{"defender": "jerk", "separation": 0.9}]}) if r["method"] != "clean" else r
            for r in proof_records()]
    assert "- Hopper IQL: no configuration on 3 or more seeds at separation ≤ 0.7." in proof_section(seen, REFS)


def test_proof_cells_of_an_earlier_update_count_are_left_out_not_paired(tmp_path):
    from eval.report_tables import proof_at_one_count
    from eval.victims import updates_for

    now = updates_for("proof", "iql", "Hopper-v5")
    old = proof_records()  # at 1000 updates
    new_clean = [dict(rec("clean", s, 500), n_updates=now) for s in range(3)]
    kept, left_out = proof_at_one_count(old + new_clean + [dict(rec("clean", 0, 1), profile="cpu")])
    # Once the profile's count is recorded, the older cells leave every proof table.
    assert {r["n_updates"] for r in kept if r["profile"] == "proof"} == {now}
    assert len(left_out) == len(old) and any(r["profile"] == "cpu" for r in kept)
    text = report.render(old + new_clean, tmp_path / "R.md", profile="cpu", refs=REFS)
    assert "| SAPA + `neighbours-value`" not in text  # no attack at the new count to pair with clean
    assert f"- Hopper IQL at 1000 updates (now {now}): {len(old)} cells, 6 configurations." in text  # clean, RS, TSS, SAPA; two defended
