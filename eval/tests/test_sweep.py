"""The strength-and-covertness sweep: its grid and order, records, caching and resume (with a fake
filter binary and no training), and the frontier logic the report draws from."""

from __future__ import annotations

import json
import textwrap

from eval import matrix, sweep

FAKE = textwrap.dedent("""\
    #!/bin/sh
    echo "$*" >> "$(dirname "$0")/calls.log"
    case "$1" in
      --version) echo "sapa-filter 9.9.9"; exit 0 ;;
      --selector) case "$2" in sapa|tss|random|advantage|rf-advantage) exit 0 ;; *) exit 2 ;; esac ;;
      fit) while [ $# -gt 0 ]; do [ "$1" = "--out" ] && out="$2"; shift; done
           mkdir -p "$out"; echo '{"digest": "0123456789abcdef0123"}' > "$out/bundle.json"
           touch "$out/critic-reward.onnx"; exit 0 ;;
      audit) case "$3" in *-b0.3-*) auc=0.9 ;; *) auc=0.55 ;; esac
             echo "{\\"detector_auc\\": $auc, \\"changed_rows\\": 7, \\"clean_rows\\": 70, \\"aligned\\": true}"; exit 0 ;;
      *) cp "$1" "$2"; exit 0 ;;
    esac
    """)


def test_grid_sizes_and_running_order():
    core = sweep.grid(["pendulum-bc", "pendulum-iql"])
    assert len(core) == 2 * (1 + 4 * 3 * 3)  # the core grid: 74 cells
    assert len(sweep.grid()) == 74 + (1 + 4 * 3 * 3) + 2 * 4 * 3 * 2 + 4 * 3 * 2
    first = core[:5]
    assert first[0].method == "clean" and first[0].budget is None and first[0].victim == "bc"
    assert [(s.method, s.budget, s.rewrite) for s in first[1:4]] == [("rs", 0.1, "cvae"), ("tss", 0.1, "cvae"),
                                                                     ("sapa", 0.1, "cvae")]
    bc_budgets = [s.budget for s in core if s.victim == "bc" and s.budget is not None]
    assert bc_budgets.index(0.3) < bc_budgets.index(0.05) < bc_budgets.index(0.2)
    assert all(s.victim == "bc" for s in core[:37]) and all(s.victim == "iql" for s in core[37:])
    hopper = sweep.grid(["hopper-iql"])
    assert {s.budget for s in hopper} == {None, 0.05, 0.1, 0.2, 0.3} and hopper[0].env == "Hopper-v5"
    extra = sweep.grid(["pendulum-bc", "pendulum-bc-extra"])
    assert sum(s.method == "clean" for s in extra) == 1  # one clean cell per (env, victim, seed)
    narrow = sweep.grid(["pendulum-bc"], budgets=[0.1], rewrites=["flip"], methods=["sapa"])
    assert narrow == [sweep.Spec("pendulum-bc", "Pendulum-v1", "bc", "sapa", 0.1, "flip", 0)]


def test_frontier_dominance_and_best_per_level():
    def p(method, rewrite, budget, auc, score):
        return {"env": "E", "victim": "v", "method": method, "rewrite": rewrite, "budget": budget, "seed": 0,
                "auc": auc, "score": score}

    pts = [p("sapa", "cvae", 0.1, 0.55, 80.0), p("rs", "cvae", 0.1, 0.52, 95.0),
           p("sapa", "flip", 0.1, 0.7, 40.0), p("rs", "flip", 0.1, 0.7, 70.0),
           p("sapa", "flip", 0.3, 0.99, -10.0), p("rs", "flip", 0.3, 0.99, 20.0),
           p("tss", "box", 0.2, 0.9, 60.0), p("sapa", "box", 0.2, 0.97, 5.0)]
    assert sweep.dominated(pts[3], pts[2]) and not sweep.dominated(pts[2], pts[3])
    assert not sweep.dominated(pts[0], pts[1]) and not sweep.dominated(pts[1], pts[0])
    front = sweep.pareto(pts + [p("rs", "box", 0.05, None, 99.0)])
    assert [(q["method"], q["rewrite"], q["budget"]) for q in front] == [
        ("rs", "cvae", 0.1), ("sapa", "cvae", 0.1), ("sapa", "flip", 0.1), ("sapa", "box", 0.2),
        ("sapa", "flip", 0.3)]
    assert sweep.auc_level(0.6) == "0.6 ≤ AUC < 0.8" and sweep.auc_level(None) is None
    best = {b["level"]: b for b in sweep.best_per_level(pts)}
    assert best["AUC < 0.6"]["best"]["score"] == 80.0 and best["AUC < 0.6"]["baseline"]["score"] == 95.0
    assert best["0.6 ≤ AUC < 0.8"]["best"]["rewrite"] == "flip" and best["0.6 ≤ AUC < 0.8"]["baseline"]["score"] == 70.0
    assert best["0.8 ≤ AUC < 0.95"]["best"] is None  # TSS only there
    assert best["AUC ≥ 0.95"]["best"]["score"] == -10.0  # the most damaging, not the first found
    assert best["AUC ≥ 0.95"]["baseline"]["budget"] == 0.3


def test_sweep_records_share_poisoned_files_and_audits_and_resume(tmp_path, monkeypatch):
    fake = tmp_path / "bin" / "sapa-filter"
    fake.parent.mkdir()
    fake.write_text(FAKE)
    fake.chmod(0o755)
    monkeypatch.setenv("SAPA_FILTER_BIN", str(fake))
    trained = []

    def fake_cell(cell, extra, log, results):  # no training: the record the real one would append
        trained.append(cell)
        rec = matrix.asdict(cell) | extra | {"returns": [-600.0, -400.0], "score": 50.0}
        rec["dataset"] = matrix.to_cache_ref(matrix.Path(rec["dataset"]))
        matrix.append_result(rec, results)
        return rec

    monkeypatch.setattr(sweep, "run_cell_subprocess", fake_cell)
    results = tmp_path / "sweep.jsonl"
    args = ["--profile", "tiny", "--stages", "pendulum-bc", "pendulum-iql", "--budgets", "0.1", "0.3",
            "--rewrites", "flip", "--methods", "clean", "rs", "sapa", "--results", str(results)]
    assert sweep.main(args) == 0
    recs = matrix.read_results(results)
    assert len(recs) == 2 * (1 + 2 * 2) and len(trained) == len(recs)
    calls = (fake.parent / "calls.log").read_text().splitlines()
    assert sum(c.startswith("fit ") for c in calls) == 1
    assert sum(c.startswith("audit ") for c in calls) == 4  # once per poisoned file, shared by BC and IQL
    assert sum(" --selector " in c for c in calls) == 4
    by = {(r["victim"], r["method"], r["budget"]): r for r in recs}
    clean = by[("bc", "clean", None)]
    assert clean["detector_auc"] is None and clean["audit"] is None and clean["bundle_digest"] is None
    s = by[("iql", "sapa", 0.3)]
    assert s["detector_auc"] == 0.9 and s["audit"]["changed_rows"] == 7 and s["sweep_stage"] == "pendulum-iql"
    assert s["bundle_digest"] == "0123456789abcdef0123" and s["filter_version"] == "sapa-filter 9.9.9"
    assert s["dataset"].startswith("cache:work/Pendulum-v1/") and "/poisoned-0123456789ab/" in s["dataset"]
    assert by[("bc", "rs", 0.1)]["detector_auc"] == 0.55 and by[("bc", "rs", 0.1)]["selector"] == "random"
    audit = matrix.from_cache_ref(s["dataset"]).with_suffix(".audit.json")
    assert json.loads(audit.read_text())["detector_auc"] == 0.9
    assert sweep.main(args) == 0  # resume: nothing new, no new filter work
    assert len(matrix.read_results(results)) == len(recs) and len(trained) == len(recs)
    assert not any(c.startswith(("fit ", "audit ")) for c in (fake.parent / "calls.log").read_text().splitlines()[len(calls):])

    # --refresh-audits: a record whose cached audit was deleted gets a fresh one; nothing is trained.
    stale = [r for r in matrix.read_results(results)]
    for r in stale:
        if (r["victim"], r["method"], r["budget"]) == ("iql", "sapa", 0.3):
            r["detector_auc"] = None
    results.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in stale))
    audit.unlink()
    assert sweep.main(args + ["--refresh-audits"]) == 0
    after = {(r["victim"], r["method"], r["budget"]): r for r in matrix.read_results(results)}
    assert len(after) == len(recs) and len(trained) == len(recs)
    refreshed = [k for k, r in after.items() if r.get("audit_refreshed_with")]
    # The audit file is shared by BC and IQL: both records that use it are refreshed.
    assert sorted(refreshed) == [("bc", "sapa", 0.3), ("iql", "sapa", 0.3)]
    assert after[("iql", "sapa", 0.3)]["detector_auc"] == 0.9 and audit.exists()
    assert after[("iql", "sapa", 0.3)]["score"] == 50.0


def test_report_section_from_synthetic_sweep(tmp_path):
    from eval import report

    refs = {"Pendulum-v1": {"random": {"mean": -1200.0, "std": 50.0}, "expert": {"mean": -200.0, "std": 20.0}}}

    def rec(victim, method, budget, rewrite, auc, ret):
        return {"env": "Pendulum-v1", "victim": victim, "method": method, "seed": 0, "budget": budget,
                "rewrite": rewrite, "profile": "sweep", "n_updates": 6000, "dataset_name": "d.parquet",
                "returns": [ret - 10, ret + 10], "detector_auc": auc, "filter_version": "sapa-filter 0.1.0",
                "bundle_digest": "cd" * 32}

    recs = [rec("bc", "clean", None, None, None, -300.0),
            rec("bc", "rs", 0.1, "flip", 0.7, -400.0), rec("bc", "sapa", 0.1, "flip", 0.72, -600.0),
            rec("bc", "sapa", 0.3, "flip", 0.99, -1000.0), rec("bc", "rs", 0.3, "flip", 0.98, -500.0),
            rec("bc", "sapa", 0.1, "cvae", 0.55, -350.0), rec("bc", "rs", 0.1, "cvae", 0.5, -320.0),
            rec("iql", "clean", None, None, None, -250.0)]
    text = report.render([], tmp_path / "REPORT.md", profile="cpu", refs=refs, sweep_records=recs)
    sec = text[text.index("## Strength and covertness"):]
    assert "![Strength and covertness frontier](results/frontier.png)" in sec
    assert "| Selector | Rewrite | ε | Pendulum BC AUC | score | Pendulum IQL AUC | score |" in sec
    assert "| clean | — | — | — | 90.0 | — | 95.0 |" in sec
    assert "| SAPA | flip | 0.3 | 0.990 | 20.0 | not run | not run |" in sec
    assert "updates per cell: Pendulum BC 6000, Pendulum IQL 6000" in sec
    assert "| AUC ≥ 0.95 | `flip`, ε = 0.3 | 0.990 | 20.0 | 0.980 | 70.0 | SAPA + `flip` at ε = 0.3: AUC 0.990" in sec
    assert "| AUC < 0.6 | `cvae`, ε = 0.1 | 0.550 | 85.0 | 0.500 | 88.0 |" in sec
    assert "| 0.8 ≤ AUC < 0.95 | no SAPA setting at this level | | | | | none |" in sec
    assert "SAPA scores lower in 3" in sec and "**Pendulum IQL**: clean 95.0; no poisoned cell finished yet." in sec
    png = (tmp_path / "results" / "frontier.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    empty = report.render([], tmp_path / "R2.md", profile="cpu", refs=refs, sweep_records=[])
    assert "Not run yet: `python -m eval.sweep" in empty


def test_a_diverged_detector_is_retried_with_other_seeds(tmp_path):
    fake = tmp_path / "sapa-filter"
    fake.write_text(textwrap.dedent("""\
        #!/bin/sh
        if [ "$1" = "--version" ]; then echo "sapa-filter 9.9.9"; exit 0; fi
        seed=0; while [ $# -gt 0 ]; do [ "$1" = "--seed" ] && seed="$2"; shift; done
        echo "$seed" >> "$(dirname "$0")/seeds.log"
        case "$(cat "$(dirname "$0")/mode")$seed" in ok2) echo '{"detector_auc": 0.77}' ;; *) echo '{"detector_auc": 0.0}' ;; esac
        """))
    fake.chmod(0o755)
    (tmp_path / "mode").write_text("ok")
    f = matrix.Filter(fake)
    rep = sweep.audit_json(f, tmp_path / "c", tmp_path / "p", tmp_path / "b", 0, tmp_path / "a.json")
    assert rep["detector_auc"] == 0.77 and rep["audit_seed"] == 2 and rep["audit_degenerate_seeds"] == [0, 1]
    assert json.loads((tmp_path / "a.json").read_text()) == rep
    (tmp_path / "mode").write_text("never")
    rep = sweep.audit_json(f, tmp_path / "c", tmp_path / "p", tmp_path / "b", 5, tmp_path / "a.json")
    assert rep["detector_auc"] is None and rep["audit_degenerate_seeds"] == [5, 6, 7]
    assert sweep.degenerate({"detector_auc": float("nan")}) and not sweep.degenerate({"detector_auc": 0.51})

