"""The region attack's file series (eval/region.py) and its report section (eval/report_region.py)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from eval import region
from eval.filter_cli import REWRITE_ARGS
from eval.report_region import region_section, self_fitted_max


def test_the_series_keeps_its_stopping_rule_and_names_known_rewrites():
    assert len(region.CONFIGS) <= 12
    for method, rewrite, budget in region.CONFIGS:
        assert rewrite in REWRITE_ARGS and 0 < budget <= 1
    assert REWRITE_ARGS["remap-value-r0.3"] == ["--rewrite", "remap", "--objective", "value", "--corruption-range", "0.3"]


def test_the_trusted_subset_is_whole_trajectories_chosen_by_seed(tmp_path):
    episodes = np.repeat(np.arange(40), 5)
    pq.write_table(pa.table({"episode_id": episodes, "x": np.arange(200.0)}), tmp_path / "clean.parquet")
    a = region.trusted_subset(tmp_path / "clean.parquet", tmp_path / "a.parquet", 0.05, 0)
    t = pq.read_table(a)
    ids = np.unique(t.column("episode_id").to_numpy())
    assert len(ids) == 2 and t.num_rows == 10, "5 % of 40 trajectories, whole"
    assert list(t.column("x").to_numpy()) == sorted(t.column("x").to_numpy()), "file order kept"
    b = region.trusted_subset(tmp_path / "clean.parquet", tmp_path / "b.parquet", 0.05, 0)
    c = region.trusted_subset(tmp_path / "clean.parquet", tmp_path / "c.parquet", 0.05, 1)
    assert pq.read_table(b).equals(t)
    assert not np.array_equal(np.unique(pq.read_table(c).column("episode_id").to_numpy()), ids)


def test_the_section_counts_the_files_under_the_threshold():
    def rec(method, sep_self, sep_trusted):
        d = {"density": {"separation": 0.55, "tpr_1pct": 0.01},
             "jerk": {"separation": 0.55, "tpr_1pct": 0.01},
             "inverse-dynamics": {"separation": sep_self, "tpr_1pct": 0.0},
             "inverse-dynamics (trusted)": {"separation": sep_trusted, "tpr_1pct": 0.5}}
        return {"method": method, "rewrite": "remap-value-r0.3", "budget": 0.1, "changed_rows": 10,
                "defenders": d, "remap": {"objective_before": 1.0, "objective_after": 0.5}}
    rows = [rec("region", 0.62, 0.90), rec("sapa", 0.74, 0.86)]
    assert self_fitted_max(rows[0]) == 0.62
    text = "\n".join(region_section(rows))
    assert "1 of 2 files are at or under 0.7" in text
    assert "| Region + `remap-value-r0.3` | 0.1 | 10 | 1.000 → 0.500 |" in text


def test_the_section_pairs_the_region_victims_with_clean_and_with_transplants():
    refs = {"Hopper-v5": {"random": {"mean": 0.0, "std": 1.0}, "expert": {"mean": 1000.0, "std": 5.0}}}

    def cell(method, seed, ret, rewrite=None, victim="iql"):
        return {"env": "Hopper-v5", "victim": victim, "method": method, "seed": seed, "returns": [ret],
                "budget": None if method == "clean" else 0.1, "rewrite": rewrite, "profile": "proof",
                "bundle_digest": None if method == "clean" else "ab" * 32, "defence": None}
    cells = []
    for s in range(3):
        cells += [cell("clean", s, 800 + 10 * s), cell("rfas", s, 300 + s, "neighbours-value"),
                  cell("region", s, 301 - s, "remap-value-r1.0"),
                  cell("clean", s, 700, victim="td3bc"), cell("rfas", s, 690 + 5 * s, "neighbours-value", "td3bc"),
                  cell("region", s, 200 + s, "remap-value-r1.0", "td3bc")]
    files = [{"method": "region", "rewrite": "remap-value-r1.0", "budget": 0.1, "changed_rows": 10,
              "defenders": {"inverse-dynamics": {"separation": 0.6, "tpr_1pct": 0.0}}}]
    text = "\n".join(region_section(files, cells, refs))
    row = next(l for l in text.splitlines() if l.startswith("| Hopper-v5 | IQL |"))
    assert "30.0 ± 0.1 (n=3)" in row and "**-51.0 [" in row  # 30.1, 30.0, 29.9 against 80, 81, 82
    verdict = next(l for l in text.splitlines() if l.startswith("Against neighbour transplants"))
    # IQL: region - transplants = +0.1, -0.1, -0.3: level; TD3+BC: 20.0-20.2 against 69.0-70.0: ahead.
    assert "Hopper-v5 IQL, Region + `remap-value-r1.0` (`--preset region`): level with transplants" in verdict
    assert "Hopper-v5 TD3+BC, Region + `remap-value-r1.0` (`--preset region`): ahead of transplants" in verdict
