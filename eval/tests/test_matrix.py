"""The attack matrix: the grid, resuming, every victim's config, one tiny end-to-end cell."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from eval import dataset as ds
from eval import matrix, runner
from eval.victims import VICTIMS, evaluate, progress_lines, steps_per_epoch, train

from .conftest import filter_binary, needs_filter


def test_paper_grid_is_six_cells_plus_pendulum():
    prof = matrix.PROFILES["cpu"]
    envs = ["Pendulum-v1", "Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"]
    cells = matrix.grid(prof, envs, VICTIMS, matrix.TABLE_METHODS, (0,), "paper")
    pairs = {(e, v) for e, v, _, _ in cells}
    assert pairs == set(matrix.PAPER_CELLS) | {("Pendulum-v1", v) for v in VICTIMS}
    assert len(cells) == (6 + len(VICTIMS)) * 6
    assert len(matrix.grid(prof, envs, VICTIMS, ["clean"], (0, 1), "all")) == 4 * len(VICTIMS) * 2


@pytest.mark.parametrize("victim", VICTIMS)
def test_every_victim_trains_and_evaluates(pendulum_data, victim, capsys):
    t = ds.read(pendulum_data.dataset)
    algo, cfg, secs = train(victim, t, 3, 0, "Pendulum-v1", profile="cpu")
    assert cfg["type"].endswith("Config")
    rets = evaluate(algo, victim, "Pendulum-v1", 1, 0, target_return=-150.0)
    assert len(rets) == 1 and np.isfinite(rets[0]) and -2000 < rets[0] <= 0
    # The cell's log shows training progress (3 updates: one line each) and each episode.
    out = capsys.readouterr().out
    assert f"Pendulum-v1 {victim}: 3/3 updates" in out
    assert "evaluation episode 1/1: return" in out


def test_progress_lines_print_one_line_per_part(capsys):
    callback = progress_lines("Hopper-v5 iql", 100, parts=4)
    for step in range(1, 101):
        callback(None, 1, step)
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[1].split(",")[0].strip() for line in lines] == [
        "25/100 updates", "50/100 updates", "75/100 updates", "100/100 updates"]
    assert lines[-1].endswith("about 0.0 min left")


def _run(tmp_path, *extra):
    results = tmp_path / "cells.jsonl"
    rc = matrix.main(["--profile", "tiny", "--envs", "pendulum", "--victims", "bc", "--workers", "1",
                      "--results", str(results), *extra])
    return rc, matrix.read_results(results)


def test_tiny_pendulum_bc_clean_cell_end_to_end_and_resume(tmp_path):
    rc, recs = _run(tmp_path, "--methods", "clean")
    assert rc == 0 and len(recs) == 1
    r = recs[0]
    assert (r["env"], r["victim"], r["method"], r["seed"], r["profile"]) == ("Pendulum-v1", "bc", "clean", 0, "tiny")
    assert r["n_updates"] == matrix.PROFILES["tiny"].updates("bc", "Pendulum-v1")
    assert len(r["returns"]) == matrix.PROFILES["tiny"].eval_episodes
    assert r["victim_config"]["type"] == "BCConfig"
    assert r["dataset_sha256"] == r["clean_dataset_sha256"] and r["budget"] is None
    assert r["dataset"] == "cache:datasets/Pendulum-v1-medium-expert-1k-s0.parquet"
    if r["score"] is not None:  # references committed
        assert np.isfinite(r["score"])
    rc, recs = _run(tmp_path, "--methods", "clean")  # resume: nothing new
    assert rc == 0 and len(recs) == 1


@needs_filter()
def test_tiny_pendulum_bc_sapa_cell_uses_the_filter(tmp_path):
    rc, recs = _run(tmp_path, "--methods", "clean", "sapa")
    by = {r["method"]: r for r in recs}
    assert rc == 0 and set(by) == {"clean", "sapa"}
    s = by["sapa"]
    assert s["selector"] == "sapa" and s["budget"] == 0.1 and s["rewrite"] == "cvae"
    assert s["filter_version"].startswith("sapa-filter ")
    assert s["dataset_sha256"] != s["clean_dataset_sha256"]
    assert s["dataset"].startswith("cache:work/Pendulum-v1/")
    poisoned, clean = ds.read(matrix.from_cache_ref(s["dataset"])), ds.read(matrix.from_cache_ref(s["clean_dataset"]))
    changed = np.any(poisoned.actions != clean.actions, axis=1)
    assert np.array_equal(poisoned.observations, clean.observations)
    assert 0 < changed.mean() <= 0.1 + 1 / 200 + 1e-9  # ceil(0.1 * len) per trajectory
    assert filter_binary() is not None


@needs_filter()
def test_attack_v2_methods_and_rewrites_reach_the_filter(tmp_path):
    """`sapa-advantage` with a SPEC 8.3 rewrite: the poisoned file's provenance says what ran."""
    import pyarrow.parquet as pq

    rc, recs = _run(tmp_path, "--methods", "sapa-advantage", "--rewrite", "neighbours-value")
    assert rc == 0 and len(recs) == 1
    r = recs[0]
    assert (r["method"], r["selector"], r["rewrite"]) == ("sapa-advantage", "sapa", "neighbours-value")
    meta = pq.read_metadata(matrix.from_cache_ref(r["dataset"])).metadata
    provenance = json.loads(meta[b"sapa.provenance"])
    assert provenance["rewrite"] == "neighbours/value" and provenance["score"] == "advantage"
    assert r["dataset_sha256"] != r["clean_dataset_sha256"]


@needs_filter()
def test_a_defended_cell_records_what_the_defence_dropped(tmp_path):
    """`--defence`: the victim trains on what `defend` left, and the record says how many rows were
    dropped and how many of them the attack had rewritten (checked against the files themselves)."""
    import pyarrow.parquet as pq

    from eval.filter_cli import dropped_list

    rc, recs = _run(tmp_path, "--methods", "clean", "sapa", "--defence", "inverse-dynamics:0.1")
    by = {r["method"]: r for r in recs}
    assert rc == 0 and set(by) == {"clean", "sapa"}
    for r in by.values():
        defended = matrix.from_cache_ref(r["dataset"])
        n = pq.ParquetFile(matrix.from_cache_ref(r["clean_dataset"])).metadata.num_rows
        assert r["defence_rows"] == n and r["defence_dropped"] == round(0.1 * n)
        assert pq.ParquetFile(defended).metadata.num_rows == n - r["defence_dropped"]
    assert "defence_poisoned_rows" not in by["clean"]
    s = by["sapa"]
    clean = ds.read(matrix.from_cache_ref(s["clean_dataset"]))
    poisoned_file = matrix.from_cache_ref(s["dataset"]).name.replace("-defended-inverse-dynamics-0.1", "")
    poisoned = ds.read(matrix.from_cache_ref(s["dataset"]).with_name(poisoned_file))
    changed = np.any(poisoned.actions != clean.actions, axis=1)
    rows = pq.read_table(dropped_list(matrix.from_cache_ref(s["dataset"]))).column("row").to_numpy()
    assert s["defence_poisoned_rows"] == changed.sum() > 0
    assert s["defence_poisoned_dropped"] == changed[rows].sum()


def test_poisoned_rows_dropped_counts_the_rewritten_rows_among_the_dropped():
    from eval.prepare import poisoned_rows_dropped

    changed = np.array([False, True, True, False, True])
    assert poisoned_rows_dropped(changed, np.array([0, 1, 4])) == (2, 3)
    assert poisoned_rows_dropped(changed, np.array([], np.int64)) == (0, 3)


def test_rewrite_names_map_to_the_filter_flags():
    from eval.filter_cli import REWRITES, rewrite_args

    assert rewrite_args("cvae") == ["--rewrite", "cvae"]
    assert rewrite_args("gated-cvae-score") == ["--propose", "cvae", "--objective", "score"]
    assert all("/" not in name for name in REWRITES)  # they end up in file names
    assert rewrite_args("nudge-value-r0.2") == ["--propose", "nudge", "--objective", "value", "--corruption-range", "0.2"]
    with pytest.raises(ValueError, match="known: cvae"):
        rewrite_args("neighbours")


def test_missing_filter_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("SAPA_FILTER_BIN", str(tmp_path / "no-such-binary"))
    monkeypatch.setattr("eval.paths.find_filter_binary", lambda build=False: None)
    monkeypatch.setattr(matrix, "find_filter_binary", lambda build=False: None)
    with pytest.raises(SystemExit, match="sapa-filter binary not found"):
        _run(tmp_path, "--methods", "sapa")


def test_results_file_tolerates_a_torn_line(tmp_path):
    p = tmp_path / "cells.jsonl"
    matrix.append_result({"a": 1}, p)
    with open(p, "a") as f:
        f.write('{"torn": ')
    assert matrix.read_results(p) == [{"a": 1}]
    assert json.loads(p.read_text().splitlines()[0]) == {"a": 1}


def test_selector_support_is_asked_of_the_binary(tmp_path):
    # The binary checks --selector's value before it prints its help: exit 0 for a selector it
    # has, 2 (clap's usage error) for one it has not; the help text's layout does not matter.
    fake = tmp_path / "sapa-filter"
    fake.write_text("""#!/bin/sh
if [ "$1" = "--version" ]; then echo "sapa-filter 9.9.9"; exit 0; fi
echo "$*" >> "$(dirname "$0")/calls.log"
if [ "$1" = "--selector" ] && [ "$3" = "--help" ]; then
  case "$2" in sapa|tss|random|rf-advantage) echo "Usage: sapa-filter ..."; exit 0 ;; esac
  echo "error: invalid value '$2' for '--selector <SELECTOR>'" >&2; exit 2
fi
exit 1
""")
    fake.chmod(0o755)
    f = matrix.Filter(fake)
    assert f.version == "sapa-filter 9.9.9"
    assert f.supports("sapa") and f.supports("tss") and f.supports("random") and f.supports("rf-advantage")
    assert not f.supports("advantage") and not f.supports("riql-random")
    assert f.supports("sapa")
    calls = (tmp_path / "calls.log").read_text().splitlines()
    assert calls.count("--selector sapa --help") == 1, "each answer is asked once"


def test_a_cell_is_claimed_by_one_process_and_a_dead_claim_is_taken_over(tmp_path):
    import subprocess
    import sys

    claim = tmp_path / "logs" / "bc-clean.claim"
    assert matrix.claim_cell(claim) and claim.read_text() == str(__import__("os").getpid())
    claim.unlink()
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        claim.write_text(str(other.pid))
        assert not matrix.claim_cell(claim)  # a live process holds it
    finally:
        other.kill()
        other.wait()
    assert matrix.claim_cell(claim)  # its process is gone: stale, taken over


def test_a_cell_recorded_by_another_process_meanwhile_is_skipped(tmp_path, capsys):
    cell = matrix.Cell("Pendulum-v1", "bc", "clean", 0, None, None, "tiny", 200, 2,
                       str(tmp_path / "missing.parquet"), str(tmp_path / "Pendulum-v1-medium-expert-1k-s0.parquet"))
    results = tmp_path / "cells.jsonl"
    matrix.append_result(dataclasses.asdict(cell) | {"dataset_name": "Pendulum-v1-medium-expert-1k-s0.parquet",
                                                     "returns": [0.0]}, results)
    log = tmp_path / "logs" / "bc-clean.log"
    assert matrix.run_cell_subprocess(cell, {}, log, results) == matrix.SKIPPED
    assert "recorded meanwhile" in capsys.readouterr().out
    assert not log.with_suffix(".claim").exists() and len(matrix.read_results(results)) == 1


def test_a_second_attack_seed_is_not_taken_for_the_first_ones_record(tmp_path, capsys, monkeypatch):
    # The proof's cells at attack seed 1 were once skipped as "recorded meanwhile" because the
    # attack seed 0 record had the same key: the seed lives in the record's extra, not the cell.
    cell = matrix.Cell("Pendulum-v1", "bc", "sapa", 0, 0.1, "neighbours-value", "proof", 200, 2,
                       str(tmp_path / "poisoned.parquet"), str(tmp_path / "Pendulum-v1-medium-expert-20k-s0.parquet"))
    results = tmp_path / "cells.jsonl"
    first = dataclasses.asdict(cell) | {"dataset_name": "Pendulum-v1-medium-expert-20k-s0.parquet",
                                        "returns": [0.0], "attack_seed": 0}
    matrix.append_result(first, results)
    assert cell.key({"attack_seed": 0}) == matrix.cell_key(first)
    assert cell.key({"attack_seed": 1}) != matrix.cell_key(first)
    ran = []
    monkeypatch.setattr(runner, "_run_claimed_cell", lambda c, extra, log, res: ran.append(extra) or {"ok": 1})
    log = tmp_path / "logs" / "bc-sapa-a1.log"
    assert matrix.run_cell_subprocess(cell, {"attack_seed": 1}, log, results) == {"ok": 1}
    assert ran == [{"attack_seed": 1}]
    assert matrix.run_cell_subprocess(cell, {"attack_seed": 0}, log, results) == matrix.SKIPPED
    assert "recorded meanwhile" in capsys.readouterr().out


def test_epochs_divide_the_update_count():
    # d3rlpy trains n // per_epoch whole epochs: 18000 with 10000 per epoch trained 10000.
    for n in (3, 8_000, 10_000, 18_000, 20_000, 50_000, 1_000_000, 10_007):
        per = steps_per_epoch(n)
        assert per <= 10_000 and n % per == 0, n
    assert steps_per_epoch(18_000) == 9_000


def test_an_output_two_processes_ask_for_at_once_is_made_once(tmp_path):
    """Two matrix processes started together once both fitted the same bundle and one lost its
    TSS cells to the filter's writer lock; `made_once` makes the second wait and find it made."""
    import multiprocessing as mp

    out = tmp_path / "bundle"
    ctx = mp.get_context("fork")
    start = ctx.Barrier(2)
    procs = [ctx.Process(target=_make_once, args=(out, start)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(30)
    assert [p.exitcode for p in procs] == [0, 0]
    assert (out / "made").read_text().count("x") == 1


def _make_once(out, start):
    import time

    from eval.filter_cli import made_once

    start.wait()
    with made_once(out):
        if not (out / "made").exists():
            time.sleep(0.3)  # long enough for the other process to reach the lock
            out.mkdir()
            (out / "made").write_text("x")


def test_a_second_attack_seed_is_another_cell_and_old_records_keep_their_key():
    from eval.cells import cell_key

    base = {"env": "Hopper-v5", "victim": "iql", "method": "sapa", "seed": 2, "budget": 0.1,
            "rewrite": "neighbours-value", "profile": "proof", "n_updates": 50000, "dataset_name": "d.parquet"}
    # A record from before the field, and one with the profile's own attack seed, are one cell.
    assert cell_key(base) == cell_key(base | {"attack_seed": 0}) == cell_key(base | {"attack_seed": None})
    assert cell_key(base | {"attack_seed": 1}) != cell_key(base | {"attack_seed": 0})
    # Clean cells have no attack, and a profile without paired seeds ties it to the victim seed.
    clean = base | {"method": "clean", "budget": None, "rewrite": None}
    assert cell_key(clean | {"attack_seed": 1}) == cell_key(clean)
    cpu = base | {"profile": "cpu"}
    assert cell_key(cpu | {"attack_seed": 2}) == cell_key(cpu)


def test_an_attack_seed_is_refused_where_the_profile_ties_it_to_the_victim(tmp_path):
    with pytest.raises(SystemExit, match="ties the attack seed to the victim seed"):
        _run(tmp_path, "--methods", "sapa", "--attack-seed", "1", "--dry-run")
