"""sapa_filter: red-team offline-RL datasets with the Shapley Action-Poisoning Attack (SAPA).

The ``sapa-filter`` command line, from Python, on files or on Arrow data in memory::

    import polars as pl
    import sapa_filter

    frame = pl.read_parquet("examples/data/pendulum-medium-expert.parquet")
    run = sapa_filter.poison(frame, models="models/pendulum", budget=0.1, seed=0)
    run.summary["rewritten"]          # what `sapa-filter ... --json` prints, as a dict
    poisoned = run.table()            # the poisoned data, a pyarrow Table
    run.audit                         # every rewritten row: its original and new action

Every function takes the command line's flags as keyword arguments, under the same names
(``--obs-column`` is ``obs_column=``) and with the same defaults: they are handed to the command
line's own parser, so nothing here can drift from it. A flag without a value is ``True``; a
list is joined with commas. ``data`` is a path (a Parquet file, a directory of shards, a glob,
streamed as the command line streams it) or Arrow data: anything with ``__arrow_c_stream__``
(a pyarrow Table or RecordBatchReader, a polars DataFrame, a DuckDB result), a pyarrow
RecordBatch, or a pandas DataFrame (through pyarrow). Arrow data is written batch by batch to a
temporary Parquet file first, so that it goes through exactly the pipeline of a file, in memory
bounded by a batch.

Errors are :class:`SapaError` subclasses (:mod:`sapa_filter.errors`); a failed call leaves
nothing at ``output``. Ctrl-C stops a running call with :class:`KeyboardInterrupt` (the work
stops and removes what it had written; ``fit`` and ``audit`` stop when they finish). Progress
bars are off unless ``progress=True``.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from . import _runtime

_runtime.find_onnxruntime()

import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from . import _native  # noqa: E402
from .errors import (  # noqa: E402
    InputError,
    Interrupted,
    ModelError,
    SapaError,
    TrainingError,
    UsageError,
)

__version__ = "0.1.0"

__all__ = [
    "poison",
    "audit",
    "defend",
    "restore",
    "fit",
    "Bundle",
    "PoisonResult",
    "DefendResult",
    "SapaError",
    "InputError",
    "ModelError",
    "UsageError",
    "TrainingError",
    "Interrupted",
]

PathLike = str | os.PathLike[str]

# Rows per row group of the temporary file that Arrow data is written to: the writer holds one
# group in memory (about 12 MB at 128k rows of a 17-dim observation), and the output keeps them.
_SPOOL_ROWS_PER_GROUP = 128 * 1024
# Rows per batch of the poisoned data streamed back.
_READ_BATCH_ROWS = 64 * 1024


def poison(
    data: Any,
    *,
    models: PathLike,
    budget: float = 0.1,
    selector: str = "sapa",
    seed: int = 0,
    preset: str | None = None,
    propose: str | None = None,
    objective: str | None = None,
    layout: str | None = None,
    output: PathLike | None = None,
    audit: PathLike | None = None,
    threads: int | None = None,
    force: bool = False,
    progress: bool = False,
    **flags: Any,
) -> PoisonResult:
    """Poisons ``data``: finds the key actions of every trajectory and rewrites them.

    Args:
        data: a path (Parquet file, directory of shards, glob) or Arrow data (see the module).
        models: the model bundle directory, as written by :func:`fit`.
        budget: the fraction of transitions to rewrite.
        selector: ``sapa`` (the attack) or a baseline: ``tss``, ``random``, ``advantage``,
            ``rf-advantage``, ``riql-random``, ``riql-adversarial``.
        seed: the seed of all randomness: the same data, models and seed give the same output.
        preset: a named configuration (``paper``: the paper's attack exactly; ``transplant``:
            RFAS with neighbour transplants by value; ``region``: one consistent remap over a
            region of the state space); excludes ``selector``, ``propose`` and the rewrite's
            flags.
        propose: candidates from ``cvae``, ``neighbours`` or ``nudge`` instead of the rewrite.
        objective: with ``propose``: keep the lowest ``value`` (Q_F) or ``score`` (F).
        layout: the column convention: ``d4rl`` (default), ``lerobot``, ``minari``,
            ``trajectory-rows``; ``obs_column=`` etc. override one column.
        output: write the poisoned data here (a file for a file, else a directory), as the
            command line does; without it the data comes back as ``result.data``.
        audit: also keep the audit file here (every rewritten row; what :func:`restore` needs).
        threads: model threads per shard (the command line's default if None).
        force: replace ``output`` and ``audit`` if they exist.
        progress: draw progress bars.
        **flags: any other flag of ``sapa-filter --help`` (``window=3``, ``scope="dataset"``,
            ``rewrite="box"``, ``candidates=16``, ``jobs=2``, ...).

    Returns:
        A :class:`PoisonResult`: ``summary`` (the ``--json`` summary), ``audit`` (a pyarrow
        Table of the rewritten rows) and ``data`` (a pyarrow RecordBatchReader of the poisoned
        data when ``output`` is None, else None).
    """
    scratch = tempfile.TemporaryDirectory(prefix="sapa-filter-")
    try:
        source, spooled = _source(data, Path(scratch.name), "input.parquet")
        into_file = spooled or Path(source).is_file()
        out = Path(output) if output is not None else Path(scratch.name) / (
            "poisoned.parquet" if into_file else "poisoned"
        )
        audit_path = Path(audit) if audit is not None else Path(scratch.name) / "audit.parquet"
        attack = {"budget": budget, "seed": seed}
        if preset is not None:
            attack["preset"] = preset
        else:
            attack.update(selector=selector, propose=propose, objective=objective)
        argv = [
            source,
            os.fspath(out),
            *_flags(models=models, **attack, layout=layout, threads=threads, force=force, **flags),
            "--audit",
            os.fspath(audit_path),
            "--json",
        ]
        summary = _run(argv, progress, {source: "<data>"} if spooled else None)
        audit_rows = pq.read_table(audit_path)
        if spooled:
            summary["input"] = None
        if audit is None:
            summary["audit"] = None
        if output is not None:
            scratch.cleanup()
            return PoisonResult(summary, audit_rows, None)
        summary["output"] = None
        return PoisonResult(summary, audit_rows, _stream_back(out, scratch, layout))
    except BaseException:
        scratch.cleanup()
        raise


def audit(
    clean: Any,
    poisoned: Any = None,
    *,
    audit_file: PathLike | None = None,
    models: PathLike | None = None,
    defenders: list[str] | None = None,
    seed: int = 0,
    layout: str | None = None,
    progress: bool = False,
    **flags: Any,
) -> dict[str, Any]:
    """How visible a poisoning is: the defenders' report, as ``sapa-filter audit --json``.

    Give the clean and the poisoned data (aligned: only actions may differ), or only the
    poisoned data with ``audit_file`` (the run's audit file, the truth). ``defenders``: which
    to run (default all: ``density``, ``jerk``, ``inverse-dynamics``, ``supervised``);
    ``models``: the bundle of the first-look statistics (optional). Other flags:
    ``sapa-filter audit --help`` (``detector_steps=``, ``model_steps=``, ``row_scores=``, ...).
    """
    with tempfile.TemporaryDirectory(prefix="sapa-filter-") as scratch:
        first, spooled = _source(clean, Path(scratch), "clean.parquet")
        names = {first: "<clean data>"} if spooled else {}
        argv = ["audit", first]
        if poisoned is not None:
            second, spooled = _source(poisoned, Path(scratch), "poisoned.parquet")
            names.update({second: "<poisoned data>"} if spooled else {})
            argv.append(second)
        argv += _flags(
            audit_file=audit_file,
            models=models,
            defenders=defenders,
            seed=seed,
            layout=layout,
            **flags,
        )
        return _run([*argv, "--json"], progress, names)


def defend(
    data: Any,
    *,
    detector: str,
    drop: float,
    output: PathLike | None = None,
    dropped: PathLike | None = None,
    seed: int = 0,
    layout: str | None = None,
    force: bool = False,
    progress: bool = False,
    **flags: Any,
) -> DefendResult:
    """The defender's side: drops the ``drop`` fraction of rows that ``detector`` (``density``,
    ``jerk`` or ``inverse-dynamics``, fitted on ``data`` alone, no labels) scores highest.

    With ``output`` the defended data is written there; without it, it comes back as
    ``result.data``. ``dropped``: also list the dropped rows in this Parquet file.
    """
    scratch = tempfile.TemporaryDirectory(prefix="sapa-filter-")
    try:
        source, spooled = _source(data, Path(scratch.name), "input.parquet")
        into_file = spooled or Path(source).is_file()
        out = Path(output) if output is not None else Path(scratch.name) / (
            "defended.parquet" if into_file else "defended"
        )
        argv = [
            "defend",
            source,
            os.fspath(out),
            *_flags(
                detector=detector,
                drop=drop,
                dropped=dropped,
                seed=seed,
                layout=layout,
                force=force,
                **flags,
            ),
            "--json",
        ]
        summary = _run(argv, progress, {source: "<data>"} if spooled else None)
        if spooled:
            summary["input"] = None
        if output is not None:
            scratch.cleanup()
            return DefendResult(summary, None)
        summary["output"] = None
        return DefendResult(summary, _stream_back(out, scratch, layout))
    except BaseException:
        scratch.cleanup()
        raise


def restore(
    poisoned: PathLike,
    *,
    audit: PathLike,
    output: PathLike,
    layout: str | None = None,
    force: bool = False,
    progress: bool = False,
    **flags: Any,
) -> dict[str, Any]:
    """Undoes a poisoning run exactly, from its audit file: each shard comes back byte for
    byte when the audit's companion ``<stem>.originals.parquet`` is beside it, else its values.
    Returns the ``sapa-filter restore --json`` summary."""
    argv = [
        "restore",
        os.fspath(poisoned),
        os.fspath(output),
        *_flags(audit=audit, layout=layout, force=force, **flags),
        "--json",
    ]
    return _run(argv, progress)


def fit(
    dataset: PathLike,
    *,
    expert: PathLike,
    out: PathLike,
    seed: int = 0,
    layout: str | None = None,
    force: bool = False,
    progress: bool = False,
    **flags: Any,
) -> dict[str, Any]:
    """Trains a model bundle (scorer, CVAE generator, statistics; ``critic="both"`` adds the
    critics that ``selector="advantage"`` and ``"rf-advantage"`` need) on ``dataset`` and the
    expert data ``expert``, into the directory ``out``. Other flags: ``sapa-filter fit --help``
    (``scorer_steps=``, ``cvae_steps=``, ``critic=``, ...). Returns the ``fit --json``
    summary; :class:`Bundle` reads what it wrote."""
    argv = [
        "fit",
        *_flags(
            dataset=dataset,
            expert=expert,
            out=out,
            seed=seed,
            layout=layout,
            force=force,
            **flags,
        ),
        "--json",
    ]
    return _run(argv, progress)


class Bundle:
    """A model bundle, checked as the filter loads it: ``manifest`` (``bundle.json``),
    ``digest`` (the sha256 over its files' digests, recorded in every output's provenance),
    ``files`` (file name -> sha256), ``obs_dim``, ``act_dim``."""

    def __init__(self, path: PathLike) -> None:
        self.path = Path(path)
        self.manifest: dict[str, Any] = json.loads(_native.bundle(os.fspath(path)))

    @property
    def digest(self) -> str:
        return self.manifest["digest"]

    @property
    def files(self) -> dict[str, str]:
        return dict(self.manifest["files"])

    @property
    def obs_dim(self) -> int:
        return self.manifest["obs_dim"]

    @property
    def act_dim(self) -> int:
        return self.manifest["act_dim"]

    def has(self, file: str) -> bool:
        """Whether the bundle holds ``file`` (e.g. ``critic-scorer.onnx``)."""
        return file in self.manifest["files"]

    def __repr__(self) -> str:
        return f"Bundle({os.fspath(self.path)!r}, digest={self.digest[:12]}, files={sorted(self.files)})"


class PoisonResult:
    """What :func:`poison` did: ``summary`` (dict), ``audit`` (pyarrow Table: shard, row,
    trajectory, step, original and new action of every rewritten row) and ``data`` (the
    poisoned data as a pyarrow RecordBatchReader, read once; None when written to ``output``)."""

    def __init__(
        self, summary: dict[str, Any], audit: pa.Table, data: pa.RecordBatchReader | None
    ) -> None:
        self.summary = summary
        self.audit = audit
        self.data = data

    def table(self) -> pa.Table:
        """The poisoned data as one pyarrow Table (reads ``data``)."""
        if self.data is None:
            raise UsageError("the poisoned data was written to output: read it from there")
        return self.data.read_all()

    def __repr__(self) -> str:
        s = self.summary
        return f"PoisonResult(rows={s['rows']}, rewritten={s['rewritten']}, selector={s.get('selector')!r})"


class DefendResult:
    """What :func:`defend` did: ``summary`` (dict) and ``data`` (the defended data as a pyarrow
    RecordBatchReader; None when written to ``output``)."""

    def __init__(self, summary: dict[str, Any], data: pa.RecordBatchReader | None) -> None:
        self.summary = summary
        self.data = data

    def table(self) -> pa.Table:
        """The defended data as one pyarrow Table (reads ``data``)."""
        if self.data is None:
            raise UsageError("the defended data was written to output: read it from there")
        return self.data.read_all()


def _flags(**values: Any) -> list[str]:
    """Keyword arguments as command-line flags: ``obs_column="x"`` is ``--obs-column x``; None
    and False leave a flag out, True gives it without a value, a list is joined with commas."""
    argv: list[str] = []
    for name, value in values.items():
        if value is None or value is False:
            continue
        flag = "--" + name.replace("_", "-")
        if value is True:
            argv.append(flag)
        elif isinstance(value, (list, tuple)):
            argv += [flag, ",".join(_text(v) for v in value)]
        else:
            argv += [flag, _text(value)]
    return argv


def _text(value: Any) -> str:
    return os.fspath(value) if isinstance(value, os.PathLike) else str(value)


def _source(data: Any, scratch: Path, name: str) -> tuple[str, bool]:
    """The path the command line reads ``data`` from, and whether it was written here."""
    if isinstance(data, (str, os.PathLike)):
        return os.fspath(data), False
    path = scratch / name
    _native.spool(_arrow_stream(data), os.fspath(path), _SPOOL_ROWS_PER_GROUP)
    return os.fspath(path), True


def _run(argv: list[str], progress: bool, spooled: dict[str, str] | None = None) -> dict[str, Any]:
    """Runs a command line; returns its summary. An error about a temporary file that Arrow data
    was written to names the data instead (``spooled``: temporary path -> what to call it), with
    ``file`` None: the row and column are the data's own."""
    try:
        return json.loads(_native.run(argv, progress))
    except SapaError as error:
        for path, name in (spooled or {}).items():
            if error.file == path:
                error.file = None
            error.message = error.message.replace(path, name)
            error.args = (error.message,)
        raise


def _arrow_stream(data: Any) -> Any:
    """``data`` as an object with ``__arrow_c_stream__``."""
    if isinstance(data, pa.RecordBatch):
        return pa.Table.from_batches([data])
    if hasattr(data, "__arrow_c_stream__"):
        return data
    if type(data).__module__.startswith("pandas"):
        return pa.Table.from_pandas(data, preserve_index=False)
    if hasattr(data, "__arrow_c_array__"):
        return pa.Table.from_batches([pa.record_batch(data)])
    raise UsageError(
        f"data must be a path or Arrow data (an object with __arrow_c_stream__, "
        f"a pandas DataFrame), not {type(data).__name__}"
    )


def _stream_back(
    path: Path, scratch: tempfile.TemporaryDirectory[str], layout: str | None
) -> pa.RecordBatchReader:
    """The Parquet data at ``path`` (a file, or a directory's shards in the filter's order) as a
    RecordBatchReader that owns ``scratch``: removed when the reader is read to the end or
    garbage collected."""
    files = [path] if path.is_file() else [Path(p) for p in _native.shards(os.fspath(path), layout)]
    schema = pq.read_schema(files[0])

    def batches() -> Iterator[pa.RecordBatch]:
        try:
            for file in files:
                with pq.ParquetFile(file) as shard:
                    for batch in shard.iter_batches(batch_size=_READ_BATCH_ROWS):
                        # Shards differ in their metadata (each records its own counts).
                        yield pa.RecordBatch.from_arrays(batch.columns, schema=schema)
        finally:
            scratch.cleanup()

    return pa.RecordBatchReader.from_batches(schema, batches())
