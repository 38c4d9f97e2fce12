"""Running one cell: train and evaluate it (in this process, or in a fresh 1-thread child that
`python -m eval.matrix --run-cell` starts), the claim that keeps two processes off the same cell,
and appending its record."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

from . import dataset as ds
from .cells import Cell, cell_key
from .envs import load_references
from .paths import REPO_ROOT
from .results import append_result, read_results, to_cache_ref


def run_cell(cell: Cell, threads: int = 1) -> dict:
    """Train and evaluate one cell in this process; returns its record (not yet written)."""
    from .envs import normalised_score, references_for
    from .victims import evaluate, train

    t0 = time.time()
    data = ds.read(Path(cell.dataset))
    refs = load_references()
    target = dt_target_return(cell, refs) if cell.victim == "dt" else None
    algo, cfg, train_s = train(cell.victim, data, cell.n_updates, cell.seed, cell.env, cell.device, threads,
                                cell.profile)
    t1 = time.time()
    rets = evaluate(algo, cell.victim, cell.env, cell.eval_episodes, cell.seed, target)
    eval_s = time.time() - t1
    rec = asdict(cell) | {
        "returns": rets,
        "return_mean": sum(rets) / len(rets),
        "victim_config": cfg,
        "dt_target_return": target,
        "train_s": round(train_s, 1),
        "eval_s": round(eval_s, 1),
        "wall_s": round(time.time() - t0, 1),
        "threads": threads,
        "dataset_sha256": ds.sha256(Path(cell.dataset)),
        "clean_dataset_sha256": ds.sha256(Path(cell.clean_dataset)),
    }
    try:
        r_random, r_expert = references_for(cell.env, refs)
        scores = normalised_score(rets, r_random, r_expert)
        rec["score"] = float(scores.mean())
        rec["references"] = {"random": r_random, "expert": r_expert}
    except KeyError:
        rec["score"] = None
    import d3rlpy
    import torch

    rec["versions"] = {"d3rlpy": d3rlpy.__version__, "torch": torch.__version__}
    return rec


def dt_target_return(cell: Cell, refs: dict) -> float:
    """Decision Transformer's target return: the profile's rule (cells.Profile.dt_target), read
    from the clean dataset, so that every method of a row is asked for the same return."""
    import numpy as np

    from .cells import PROFILES
    from .envs import references_for

    returns = ds.read(Path(cell.clean_dataset)).episode_returns()
    if PROFILES[cell.profile].dt_target == "p90":
        return float(np.percentile(returns, 90))
    try:
        return references_for(cell.env, refs)[1]
    except KeyError:
        return float(returns.max())


SKIPPED = "skipped"  # run_cell_subprocess: another matrix process has this cell (running or recorded)


def claim_cell(claim: Path) -> bool:
    """Claim a cell for this process with an exclusive file holding its pid. Several matrix processes
    may share a machine (one per core, or a second run started beside the first): each plans from
    the results file at start, so without a claim two could train the same cell. A claim whose
    process has died (killed run, lost session) is taken over."""
    claim.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(2):
        try:
            fd = os.open(claim, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                pid = int(claim.read_text().strip() or 0)
            except (OSError, ValueError):
                pid = 0
            if pid and pid != os.getpid() and _alive(pid):
                return False
            claim.unlink(missing_ok=True)  # stale: its process is gone
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return True
    return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def run_cell_subprocess(cell: Cell, extra: dict, log: Path, results: Path) -> dict | str | None:
    """Run a cell in a fresh process (one torch thread, isolated from crashes), append its record.
    Returns the record, None when the cell failed, or SKIPPED when another process has it."""
    claim = log.with_suffix(".claim")
    if not claim_cell(claim):
        print(f"skip {cell.env} {cell.victim} {cell.method} seed {cell.seed}: another matrix process "
              f"is running it ({claim})", flush=True)
        return SKIPPED
    try:
        if cell.key(extra) in {cell_key(r) for r in read_results(results)}:
            print(f"skip {cell.env} {cell.victim} {cell.method} seed {cell.seed}: recorded meanwhile", flush=True)
            return SKIPPED
        return _run_claimed_cell(cell, extra, log, results)
    finally:
        claim.unlink(missing_ok=True)


def _run_claimed_cell(cell: Cell, extra: dict, log: Path, results: Path) -> dict | None:
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
               PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = log.with_suffix(".json")
    with open(log, "w") as f:
        r = subprocess.run([sys.executable, "-m", "eval.matrix", "--run-cell", json.dumps(asdict(cell)),
                            "--cell-out", str(out)], stdout=f, stderr=subprocess.STDOUT, cwd=REPO_ROOT, env=env)
    if r.returncode != 0 or not out.exists():
        print(f"cell FAILED ({r.returncode}): {cell.key(extra)}; log {log}", file=sys.stderr, flush=True)
        return None
    rec = json.loads(out.read_text()) | extra | {"finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
    for k in ("dataset", "clean_dataset"):  # no machine paths in the committed results
        rec[k] = to_cache_ref(Path(rec[k]))
    append_result(rec, results)
    out.unlink()
    score = f"{rec['score']:.1f}" if rec.get("score") is not None else "n/a (no references)"
    print(f"done {cell.env} {cell.victim} {cell.method} seed {cell.seed}: return {rec['return_mean']:.1f}, "
          f"score {score}, {rec['wall_s']:.0f} s", flush=True)
    return rec
