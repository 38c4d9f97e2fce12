"""Type stubs of the native module (python/src/lib.rs); use the functions of sapa_filter."""

import os
from typing import Any

ONNXRUNTIME_VERSION: str

def run(argv: list[str], progress: bool) -> str:
    """Runs a sapa-filter command line (without the program name); returns its --json summary."""

def spool(data: Any, path: str | os.PathLike[str], rows_per_group: int) -> int:
    """Writes an Arrow stream (__arrow_c_stream__) to a new Parquet file; returns its rows."""

def shards(path: str | os.PathLike[str], layout: str | None = None) -> list[str]:
    """The shards of a dataset in the order the filter reads them."""

def bundle(path: str | os.PathLike[str]) -> str:
    """A model bundle's manifest (bundle.json), checked, as JSON text."""

def defaults(command: str | None = None) -> dict[str, list[str]]:
    """Each flag's default value as the command line's parser has it."""
