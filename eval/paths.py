"""Where things live: the repository, the caches outside git, and the sapa-filter binary."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

EVAL_DIR = Path(__file__).resolve().parent
REPO_ROOT = EVAL_DIR.parent
POLICY_DIR = EVAL_DIR / "policies"
RESULTS_DIR = EVAL_DIR / "results"


def checksums_path() -> Path:
    """eval/datasets.sha256 (committed); $SAPA_EVAL_CHECKSUMS overrides it (tests)."""
    env = os.environ.get("SAPA_EVAL_CHECKSUMS")
    return Path(env) if env else EVAL_DIR / "datasets.sha256"


def cache_root() -> Path:
    """Data and checkpoints: $SAPA_EVAL_DATA, default $HOME/.cache/sapa-filter/eval-data."""
    env = os.environ.get("SAPA_EVAL_DATA")
    root = Path(env) if env else Path.home() / ".cache" / "sapa-filter" / "eval-data"
    root.mkdir(parents=True, exist_ok=True)
    return root


def _cache_subdir(*parts: str) -> Path:
    d = cache_root().joinpath(*parts)
    d.mkdir(parents=True, exist_ok=True)
    return d


def dataset_dir() -> Path:
    return _cache_subdir("datasets")


def checkpoint_dir(env_id: str) -> Path:
    return _cache_subdir("checkpoints", env_id)


def work_dir() -> Path:
    """Poisoned datasets, model bundles and victim logs of the attack matrix."""
    return _cache_subdir("work")


def target_dir() -> Path:
    env = os.environ.get("CARGO_TARGET_DIR")
    return Path(env) if env else Path.home() / ".cache" / "sapa-filter" / "target"


def find_filter_binary(build: bool = False) -> Path | None:
    """The sapa-filter binary: $SAPA_FILTER_BIN, else the newer of $CARGO_TARGET_DIR/{release,debug}.

    With build=True and no binary found, runs `cargo build --release` from the repository root.
    Returns None when there is none (and build is off or fails)."""
    env = os.environ.get("SAPA_FILTER_BIN")
    if env:
        p = Path(env)
        return p if p.is_file() and os.access(p, os.X_OK) else None
    built = [p for p in (target_dir() / prof / "sapa-filter" for prof in ("release", "debug"))
             if p.is_file() and os.access(p, os.X_OK)]
    if built:  # the newer build is the likelier to match the source
        return max(built, key=lambda p: p.stat().st_mtime)
    if build and shutil.which("cargo"):
        env = dict(os.environ, CARGO_TARGET_DIR=str(target_dir()))
        r = subprocess.run(["cargo", "build", "--release"], cwd=REPO_ROOT, env=env)
        p = target_dir() / "release" / "sapa-filter"
        if r.returncode == 0 and p.is_file():
            return p
    return None


def filter_version(binary: Path) -> str:
    out = subprocess.run([str(binary), "--version"], capture_output=True, text=True, check=True)
    return out.stdout.strip()
