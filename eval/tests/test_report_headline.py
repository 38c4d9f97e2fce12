"""The report's opening: one Table-1-layout table per body from paired proof cells, and its reading."""

from __future__ import annotations

from eval.report_headline import headline_section

REFS = {env: {"random": {"mean": 0.0, "std": 1.0}, "expert": {"mean": 1000.0, "std": 5.0, "policy": "SAC step 1"}}
        for env in ("HalfCheetah-v5", "Hopper-v5", "Walker2d-v5")}


def rec(method, seed, ret, rewrite="neighbours-value", victim="iql", env="Hopper-v5", **extra):
    r = {"env": env, "victim": victim, "method": method, "seed": seed, "returns": [ret],
         "budget": None if method == "clean" else 0.1, "rewrite": None if method == "clean" else rewrite,
         "profile": "proof", "n_updates": 1000, "bundle_digest": None if method == "clean" else "ab" * 32,
         "defence": None}
    return r | extra


def records():
    out = []
    for s in range(3):
        out += [rec("clean", s, 800 + 10 * s), rec("sapa", s, 500 + s), rec("tss", s, 520 + 3 * s),
                rec("rs", s, 700 - s), rec("rfas", s, 300 + 2 * s), rec("sapa", s, 400, rewrite="cvae"),
                rec("riql-adversarial", s, 780, rewrite="cvae"),
                # Not the headline's: another budget, a defended cell, a GPU's seeds, another profile.
                rec("region", s, 10, rewrite="remap-value-r1.0", budget=0.2),
                rec("sapa", s, 5, defence="inverse-dynamics:0.1"),
                rec("tss", s, 5, device="cuda"), rec("rs", s, 5, profile="cpu")]
    return out


def row(lines, victim):
    return [c.strip() for c in next(l for l in lines if l.startswith(f"| {victim} |")).split("|")[1:-1]]


def test_one_table_per_body_with_paired_differences_against_clean():
    lines = headline_section(records(), REFS)
    text = "\n".join(lines)
    assert "### HalfCheetah" in text and "### Walker2d" in text
    assert "Not measured yet" in text.split("### Hopper")[0]  # HalfCheetah has no cells
    cells = row(lines, "IQL")
    assert len(cells) == 9
    assert cells[1].startswith("81.0 ± ") and "(n=3)" in cells[1]
    # The paper preset: 400 - (800, 810, 820) -> -40, -41, -42 (normalised by 10): mean -41.0.
    assert cells[2].startswith("40.0 ± 0.0 (n=3) <br>− clean **-41.0 [")
    assert cells[3].startswith("50.1 ± ")  # SAPA + transplants
    assert cells[7].startswith("78.0 ± 0.0 (n=3) <br>− clean ")  # RIQL, keyed without its rewrite
    assert cells[8] == "not run"  # the region cells are at another budget
    assert not any(l.startswith("| TD3+BC |") for l in lines)  # no cells, no row


def test_the_reading_names_the_strongest_and_sapa_against_tss_and_rs():
    lines = headline_section(records(), REFS)
    read = next(l for l in lines if l.startswith("Reading (Hopper)"))
    # RFAS: 30.0, 30.2, 30.4 against 80, 81, 82 -> the largest damage, -50.8.
    assert "the strongest is RFAS + `neighbours-value` (`--preset transplant`), -50.8 [" in read
    assert "(excludes 0)" in read
    # SAPA - TSS: 50.0-52.0, 50.1-52.3, 50.2-52.6 -> about -2.2, resolved; SAPA - RS about -19.
    against_tss = read.split("SAPA − TSS ")[1].split(";")[0]
    assert against_tss.startswith("-2.2 [") and "a tie" not in against_tss
    assert "SAPA − RS -19." in read
    assert "the paper's attack at 0.49 × clean (n=3; the paper's Table 1: 0.25)" in read


def test_a_second_attack_seed_gets_its_own_section_and_stays_out_of_the_pairs(tmp_path):
    from eval import report

    extra = [rec("sapa", s, 100, attack_seed=1, bundle_digest="cd" * 32) for s in range(3)]
    text = report.render(records() + extra, tmp_path / "REPORT.md", profile="cpu", refs=REFS)
    # The headline still pairs the attack seed 0 bundle alone (two bundles would not pair).
    assert "50.1 ± " in text.split("### Hopper")[1].split("### Walker2d")[0]
    section = text.split("## Attack seeds")[1].split("\n## ")[0]
    rows = [l for l in section.splitlines() if l.startswith("| Hopper | IQL | SAPA + `neighbours-value` |")]
    # Each attack seed beside the other, each paired with clean on its own bundle.
    assert rows[0].startswith("| Hopper | IQL | SAPA + `neighbours-value` | 0 | 50.1 ± 0.1 (n=3) | **-30.9 [")
    assert rows[1].startswith("| Hopper | IQL | SAPA + `neighbours-value` | 1 | 10.0 ± 0.0 (n=3) | **-71.0 [")
    # Pooled over both bundles: each bundle alone excludes 0, but two bundles 40 points apart leave
    # about 1 df, and the pooled interval does not.
    assert rows[2].startswith("| Hopper | IQL | SAPA + `neighbours-value` | pooled (0, 1) | — | -50.9 [")
    assert rows[2].endswith("(n=3×2, df 1.0) | — |") and "**" not in rows[2]


def test_each_attack_seed_says_how_visible_its_own_file_is():
    from eval.report_headline import attack_seed_section

    def audited(r, sha, sep):
        return r | {"dataset_sha256": sha, "audit": {"defenders": [{"defender": "inverse-dynamics", "separation": sep}]}}

    base = [audited(r, "a0", 0.91) if r["method"] == "sapa" and r["rewrite"] == "neighbours-value" else r
            for r in records()]
    extra = [audited(rec("sapa", s, 100, attack_seed=1, bundle_digest="cd" * 32), "a1", 0.62) for s in range(3)]
    lines = attack_seed_section(base + extra, REFS, trusted={"a1": 0.97})
    rows = [l for l in lines if l.startswith("| Hopper | IQL | SAPA + `neighbours-value` |")]
    assert rows[0].endswith("| 0.910 / — |")  # seed 0's file: self-fitted only, no trusted audit
    assert rows[1].endswith("| 0.620 / 0.970 |")  # seed 1's own file, not seed 0's


def test_the_crossed_interval_counts_bundles_and_victim_seeds_as_random():
    import numpy as np
    import pytest

    from eval.paired import crossed_interval

    # Bundle means -31 / -71 (MS_b = 3 * 2 * 20^2 = 2400), seed means -50 / -51 / -52 (MS_s = 2).
    d = np.array([[-30.0, -31.0, -32.0], [-70.0, -71.0, -72.0]])
    mean, se, df, low, high = crossed_interval(d)
    assert mean == pytest.approx(-51.0)
    assert se == pytest.approx((2402 / 6) ** 0.5)
    assert df == pytest.approx(2402 ** 2 / (2400 ** 2 + 2 ** 2 / 2))
    assert low < -250 and high > 150  # t at ~1 df is about 12.7
    # Bundles that agree: the victims' spread alone, df near S - 1.
    same = np.array([[-30.0, -40.0, -50.0], [-30.0, -40.0, -50.0]])
    mean, se, df, low, high = crossed_interval(same)
    assert mean == -40.0 and df == pytest.approx(2.0) and high < 0
    with pytest.raises(ValueError):
        crossed_interval(np.array([[1.0, 2.0]]))


def test_the_strongest_is_said_to_lead_only_where_its_seeds_show_a_lead():
    tie = records() + [rec("region", s, 301 - s, rewrite="remap-value-r1.0") for s in range(3)]
    read = next(l for l in headline_section(tie, REFS) if l.startswith("Reading (Hopper)"))
    # Region 30.1, 30.0, 29.9 against RFAS 30.0, 30.2, 30.4: -0.2 on average, and a tie.
    assert ", level with RFAS + `neighbours-value` (`--preset transplant`) (" in read
    read = next(l for l in headline_section(records(), REFS) if l.startswith("Reading (Hopper)"))
    # Alone, RFAS (30.2) against the paper preset (40.0): ahead by about 10 on every seed.
    assert ", ahead of SAPA + `cvae` (`--preset paper`) (-9.8 [" in read
