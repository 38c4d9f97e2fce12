"""The names in the work folder (`work/ENV/DATASET-SHA12/{bundle-sN-eEXPERTSHA, poisoned-DIGEST12,
logs}/` under the cache), written once here for the matrix, the sweep and eval.selection."""

from __future__ import annotations

from pathlib import Path

from . import dataset as ds
from .filter_cli import bundle_digest
from .paths import work_dir


def env_dir(env_id: str) -> Path:
    return work_dir() / env_id


def stem_dir(env_id: str, dataset: Path) -> Path:
    """The work folder of one dataset, keyed by its content: a rebuilt dataset never meets an old
    bundle."""
    return env_dir(env_id) / f"{dataset.stem}-{ds.sha256(dataset)[:12]}"


def dataset_name(stem: Path) -> str:
    """The file name of the dataset a work folder was made from (stem_dir's inverse)."""
    return stem.name.rsplit("-", 1)[0] + ".parquet"


def bundle_dir(stem: Path, seed: int, expert: Path) -> Path:
    """A model bundle, keyed by its fit seed and the expert data D_E it was fitted with."""
    return stem / f"bundle-s{seed}-e{ds.sha256(expert)[:8]}"


def poisoned_dir(stem: Path, bundle: Path | None) -> Path:
    """Where a bundle's poisoned datasets go: named by its digest, so a refitted bundle never
    meets old files."""
    digest = bundle_digest(bundle)
    return stem / (f"poisoned-{digest[:12]}" if digest else "poisoned")


def scope_tag(scope: str) -> str:
    """The scope's part of a file name: none for the default, so its names stay as they were."""
    return "" if scope == "trajectory" else f"-{scope}"


def poisoned_name(method: str, budget: float, rewrite: str, seed: int, scope: str = "trajectory") -> str:
    return f"{method}-b{budget}-{rewrite}-s{seed}{scope_tag(scope)}.parquet"


def log_path(stem: Path, name: str) -> Path:
    """A cell's log (its claim and output files sit beside it)."""
    return stem / "logs" / f"{name}.log"
