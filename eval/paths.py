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


# The checksums recorded before machine kinds were (sessions of 2026-12-12 to 16; that machine's
# kind was not recorded). Read where this kind of machine has no file of its own.
LEGACY_CHECKSUMS = EVAL_DIR / "datasets.sha256"


def machine_kind() -> str:
    """What decides the last bits of the datasets' arithmetic on this machine: the CPU vendor
    (MuJoCo's and ONNX Runtime's kernels) and the highest SIMD target numpy dispatches to here
    (its vectorised sin/cos). On 2026-12-16 an AMD machine whose numpy stops at X86_V3 (AVX2)
    made Pendulum data whose bytes differ from the legacy checksums (eval/NOTES.md)."""
    vendor = "unknown-vendor"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("vendor_id"):
                vendor = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

        level = ([t for t in __cpu_dispatch__ if __cpu_features__.get(t)] or ["baseline"])[-1]
    except ImportError:
        level = "numpy-unknown"
    import platform

    return f"{platform.machine()}-{vendor}-{level}"


def checksums_path() -> Path:
    """The committed checksums of this kind of machine, eval/checksums/KIND.sha256 (made when
    the first dataset is recorded); $SAPA_EVAL_CHECKSUMS overrides it (tests)."""
    env = os.environ.get("SAPA_EVAL_CHECKSUMS")
    return Path(env) if env else EVAL_DIR / "checksums" / f"{machine_kind()}.sha256"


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


def expert_dir(env_id: str) -> Path:
    """The experts' committed state (resume checkpoints, evaluation history, actor snapshots):
    eval/experts/ENV in the repository, so that a run survives a new machine; $SAPA_EXPERT_DIR
    replaces eval/experts (tests)."""
    env = os.environ.get("SAPA_EXPERT_DIR")
    d = (Path(env) if env else EVAL_DIR / "experts") / env_id
    d.mkdir(parents=True, exist_ok=True)
    return d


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
