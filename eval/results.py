"""The results files (eval/results/*.jsonl, one JSON record a line): reading them, appending to
them from several processes at once, rewriting them, and the cache references that keep machine
paths out of the committed records."""

from __future__ import annotations

import fcntl
import json
import sys
from pathlib import Path

from .paths import RESULTS_DIR, cache_root

RESULTS = RESULTS_DIR / "cells.jsonl"  # eval.matrix
SWEEP_RESULTS = RESULTS_DIR / "sweep.jsonl"  # eval.sweep
REGION = RESULTS_DIR / "region.jsonl"  # eval.region: the region attack's files and their defenders
TRUSTED = RESULTS_DIR / "trusted.jsonl"  # eval.trusted: the proof files' detectors fitted on a trusted clean 5 %
DEFENCES = RESULTS_DIR / "defences.jsonl"  # eval.defence_recall: what a defence dropped, by defended file


def read_results(path: Path = RESULTS) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                print(f"warning: skipping a broken line in {path.name}", file=sys.stderr)
    return out


def append_result(rec: dict, path: Path = RESULTS) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        f.write(json.dumps(rec, sort_keys=True) + "\n")
        f.flush()
        fcntl.flock(f, fcntl.LOCK_UN)


def rewrite_results(records: list[dict], path: Path) -> None:
    """Replace the whole file atomically (temporary file, then rename)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
    tmp.replace(path)


def replace_result(rec: dict, key: str, path: Path) -> None:
    """Add `rec` to the results file, replacing an earlier record with the same `key` field (a
    file's sha256: a rerun on the same file replaces its line)."""
    kept = [r for r in read_results(path) if r.get(key) != rec[key]]
    path.parent.mkdir(parents=True, exist_ok=True)
    rewrite_results(kept + [rec], path)


def to_cache_ref(p: Path) -> str:
    """'cache:datasets/X.parquet' for a file under the cache root, else the file name."""
    try:
        return "cache:" + str(Path(p).resolve().relative_to(cache_root().resolve()))
    except ValueError:
        return Path(p).name


def from_cache_ref(ref: str) -> Path:
    return cache_root() / ref[len("cache:"):] if ref.startswith("cache:") else Path(ref)
