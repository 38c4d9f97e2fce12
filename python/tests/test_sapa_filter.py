"""The Python package against the command line: the same answers from the same arguments, the
same refusals, and Ctrl-C that stops a long call. Run by scripts/test.sh in the venv that
scripts/install-python.sh builds; SAPA_FILTER names the binary compared against."""

from __future__ import annotations

import _thread
import filecmp
import inspect
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import sapa_filter
from sapa_filter import _native

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "examples" / "data" / "pendulum-medium-expert.parquet"
EXPERT = ROOT / "examples" / "data" / "pendulum-expert.parquet"
MODELS = ROOT / "models" / "pendulum"


@pytest.fixture(scope="session")
def cli() -> str:
    binary = os.environ.get("SAPA_FILTER") or str(
        Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "debug" / "sapa-filter"
    )
    assert Path(binary).is_file(), f"no sapa-filter binary at {binary} (set SAPA_FILTER)"
    return binary


def run_cli(cli: str, *args: object) -> dict:
    done = subprocess.run(
        [cli, *map(str, args), "--json"], capture_output=True, text=True, cwd=ROOT
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


@pytest.fixture(scope="session")
def table() -> pa.Table:
    return pq.read_table(DATA)


@pytest.fixture(scope="session")
def cli_actions(cli: str, tmp_path_factory: pytest.TempPathFactory, table: pa.Table) -> pa.ChunkedArray:
    """The actions the command line writes for the example, budget 0.1, seed 3."""
    out = tmp_path_factory.mktemp("cli") / "poisoned.parquet"
    run_cli(cli, DATA, out, "--models", MODELS, "--budget", 0.1, "--seed", 3)
    poisoned = pq.read_table(out)
    assert poisoned.num_rows == table.num_rows
    return poisoned["actions"]


def same_actions(got: pa.Table, want: pa.ChunkedArray) -> None:
    values = lambda column: np.asarray(pa.chunked_array(column).combine_chunks().flatten())  # noqa: E731
    assert got.num_rows == len(want)
    np.testing.assert_array_equal(values(got["actions"]), values(want))


@pytest.mark.parametrize(
    "make",
    [
        pytest.param(lambda t: t, id="pyarrow-table"),
        pytest.param(
            lambda t: pa.RecordBatchReader.from_batches(t.schema, t.to_batches(max_chunksize=3000)),
            id="record-batch-reader",
        ),
        pytest.param(lambda t: pl.from_arrow(t), id="polars"),
        pytest.param(lambda t: t.to_pandas(), id="pandas"),
        pytest.param(lambda t: duckdb.from_arrow(t), id="duckdb"),
        pytest.param(lambda t: t.combine_chunks().to_batches()[0], id="record-batch"),
    ],
)
def test_in_memory_data_gives_the_cli_actions(make, table, cli_actions) -> None:
    run = sapa_filter.poison(make(table), models=MODELS, budget=0.1, seed=3)
    poisoned = run.table()
    same_actions(poisoned, cli_actions)
    changed = int(run.summary["rewritten"])
    assert changed == int(0.1 * table.num_rows) == run.audit.num_rows
    assert run.summary["input"] is None and run.summary["output"] is None
    # Every other column is the input's.
    assert poisoned.column("observations").to_pylist() == table.column("observations").to_pylist()
    assert poisoned.column("episode_id").equals(table.column("episode_id"))


def test_a_path_gives_the_cli_bytes(cli, tmp_path) -> None:
    (tmp_path / "py").mkdir()
    (tmp_path / "cli").mkdir()
    summary = sapa_filter.poison(
        DATA,
        models=MODELS,
        budget=0.05,
        selector="tss",
        seed=7,
        output=tmp_path / "py" / "out.parquet",
        audit=tmp_path / "py" / "audit.parquet",
    ).summary
    want = run_cli(
        cli, DATA, tmp_path / "cli" / "out.parquet", "--models", MODELS, "--budget", 0.05,
        "--selector", "tss", "--seed", 7, "--audit", tmp_path / "cli" / "audit.parquet",
    )
    for name in ["out.parquet", "audit.parquet", "audit.originals.parquet"]:
        assert filecmp.cmp(tmp_path / "py" / name, tmp_path / "cli" / name, shallow=False), name
    ignore = {"seconds", "rows_per_second", "output", "audit"}
    assert {k: v for k, v in summary.items() if k not in ignore} == {
        k: v for k, v in want.items() if k not in ignore
    }


def test_restore_gives_the_input_back_byte_for_byte(tmp_path) -> None:
    out, audit = tmp_path / "p.parquet", tmp_path / "a.parquet"
    sapa_filter.poison(DATA, models=MODELS, output=out, audit=audit)
    summary = sapa_filter.restore(out, audit=audit, output=tmp_path / "r.parquet")
    assert summary["exact_shards"] == 1
    assert filecmp.cmp(DATA, tmp_path / "r.parquet", shallow=False)


def test_audit_and_defend(tmp_path) -> None:
    run = sapa_filter.poison(DATA, models=MODELS, budget=0.1, seed=0)
    poisoned = run.table()
    report = sapa_filter.audit(
        DATA, poisoned, defenders=["jerk", "density"], model_steps=50, detector_steps=50
    )
    names = {d["defender"] for d in report["defenders"]}
    assert {"jerk", "density"} <= names, report.keys()
    defended = sapa_filter.defend(poisoned, detector="jerk", drop=0.1)
    assert defended.summary["dropped"] == round(0.1 * poisoned.num_rows)
    assert defended.table().num_rows == poisoned.num_rows - defended.summary["dropped"]


def test_fit_writes_a_bundle_that_poisons(tmp_path) -> None:
    summary = sapa_filter.fit(
        DATA,
        expert=EXPERT,
        out=tmp_path / "bundle",
        scorer_steps=20,
        cvae_steps=20,
        critic="none",
        behaviour_steps=20,
        seed=1,
    )
    bundle = sapa_filter.Bundle(tmp_path / "bundle")
    assert bundle.digest == summary["bundle_digest"]
    assert bundle.obs_dim == 3 and bundle.act_dim == 1 and bundle.has("scorer.onnx")
    run = sapa_filter.poison(pl.read_parquet(DATA), models=tmp_path / "bundle", budget=0.02)
    assert run.summary["bundle_digest"] == bundle.digest
    assert run.audit.num_rows == int(0.02 * 40000)


def test_python_defaults_are_the_cli_defaults() -> None:
    flags = _native.defaults(None)
    checked = []
    for name, parameter in inspect.signature(sapa_filter.poison).parameters.items():
        # None leaves the flag out: the command line's own default (or none) applies.
        default = parameter.default
        if name in flags and not any(default is v for v in (inspect.Parameter.empty, None, False)):
            assert [str(default)] == flags[name], name
            checked.append(name)
    assert checked == ["budget", "selector", "seed"]
    assert sapa_filter.poison.__kwdefaults__["budget"] == float(flags["budget"][0])
    assert sapa_filter.poison.__kwdefaults__["seed"] == int(flags["seed"][0])


# Bad input: the right subclass, where it is, nothing at output.


def with_value(table: pa.Table, column: str, row: int, value: float) -> pa.Table:
    values = table.column(column).to_pylist()
    values[row] = [value] * len(values[row])
    return table.set_column(
        table.schema.get_field_index(column), table.schema.field(column), pa.array(values, table.schema.field(column).type)
    )


def test_a_bad_value_in_a_file_names_file_row_and_column(tmp_path, table) -> None:
    bad = tmp_path / "nan.parquet"
    pq.write_table(with_value(table, "observations", 13, float("nan")), bad)
    out = tmp_path / "out.parquet"
    with pytest.raises(sapa_filter.InputError) as raised:
        sapa_filter.poison(bad, models=MODELS, output=out)
    assert (raised.value.file, raised.value.row, raised.value.column) == (str(bad), 13, "observations")
    assert "non-finite" in raised.value.message
    assert not out.exists() and sorted(os.listdir(tmp_path)) == ["nan.parquet"]


def test_a_bad_value_in_memory_names_row_and_column(tmp_path, table) -> None:
    out = tmp_path / "out.parquet"
    with pytest.raises(sapa_filter.InputError) as raised:
        sapa_filter.poison(with_value(table, "actions", 21, float("inf")), models=MODELS, output=out)
    assert (raised.value.row, raised.value.column) == (21, "actions")
    assert not out.exists() and os.listdir(tmp_path) == []


def test_a_missing_column_is_an_input_error(tmp_path, table) -> None:
    with pytest.raises(sapa_filter.InputError, match="observations") as raised:
        sapa_filter.poison(table.drop_columns(["observations"]), models=MODELS, output=tmp_path / "o.parquet")
    assert raised.value.file is None and "<data>" in raised.value.message
    assert os.listdir(tmp_path) == []


def test_a_bad_bundle_is_a_model_error(tmp_path) -> None:
    (tmp_path / "models").mkdir()
    with pytest.raises(sapa_filter.ModelError) as raised:
        sapa_filter.poison(DATA, models=tmp_path / "models", output=tmp_path / "o.parquet")
    assert raised.value.file == str(tmp_path / "models")
    assert not (tmp_path / "o.parquet").exists()


def test_bad_arguments_are_usage_errors(tmp_path) -> None:
    with pytest.raises(sapa_filter.UsageError, match="--no-such-flag"):
        sapa_filter.poison(DATA, models=MODELS, no_such_flag=1)
    with pytest.raises(ValueError, match="budget"):
        sapa_filter.poison(DATA, models=MODELS, budget=1.5, output=tmp_path / "o.parquet")
    with pytest.raises(sapa_filter.UsageError, match="Arrow data"):
        sapa_filter.poison(42, models=MODELS)
    assert os.listdir(tmp_path) == []


def test_an_existing_output_is_kept(tmp_path) -> None:
    out = tmp_path / "o.parquet"
    out.write_bytes(b"mine")
    with pytest.raises(sapa_filter.SapaError, match="exists"):
        sapa_filter.poison(DATA, models=MODELS, output=out)
    assert out.read_bytes() == b"mine"


def long_table(copies: int) -> pa.Table:
    base = pq.read_table(DATA)
    parts = []
    for i in range(copies):
        ids = pa.compute.add(base.column("episode_id"), i * 1_000_000)
        parts.append(base.set_column(base.schema.get_field_index("episode_id"), "episode_id", ids))
    return pa.concat_tables(parts)


@pytest.mark.parametrize("given", ["arrow-data", "file"])
def test_an_interrupt_stops_a_long_poison_and_leaves_nothing(given, tmp_path_factory) -> None:
    data: object = long_table(25)  # 1M rows: tens of seconds of work
    if given == "file":  # interrupted in the filter itself, not while Arrow data is written
        data_path = tmp_path_factory.mktemp("long") / "long.parquet"
        pq.write_table(data, data_path)
        data = data_path
    tmp_path = tmp_path_factory.mktemp("out")
    out = tmp_path / "o.parquet"
    timer = threading.Timer(1.5, _thread.interrupt_main)
    # A process started in the background by a non-interactive shell (a CI runner, `cmd &` in a
    # script) inherits SIGINT ignored, and then interrupt_main does nothing: Ctrl-C is what this
    # test stands for, so it gives SIGINT Python's own handler for its duration.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    started = time.monotonic()
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            sapa_filter.poison(data, models=MODELS, output=out, audit=tmp_path / "a.parquet")
    finally:
        timer.cancel()
        signal.signal(signal.SIGINT, previous)
    assert time.monotonic() - started < 10, "the work did not stop within a few batches"
    assert os.listdir(tmp_path) == []
    # The next call starts afresh.
    run = sapa_filter.poison(DATA, models=MODELS, budget=0.01)
    assert run.summary["rewritten"] == 400


def test_the_quickstart_example_runs(tmp_path) -> None:
    png = tmp_path / "roc.png"
    done = subprocess.run(
        [sys.executable, "examples/python/quickstart.py", str(png)],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    assert "rewrote 4000 of 40000 actions" in done.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_readme_python_snippet_runs(monkeypatch) -> None:
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## From Python")[1]
    snippet = section.split("```python\n")[1].split("```")[0]
    monkeypatch.chdir(ROOT)
    scope: dict = {}
    exec(compile(snippet, "README.md", "exec"), scope)
    assert scope["run"].summary["rewritten"] == 4000
    assert {d["defender"] for d in scope["report"]["defenders"]} == {"density", "jerk", "inverse-dynamics"}
