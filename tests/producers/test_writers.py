"""Files from every Parquet writer's settings: poisoned, read back by every reader, restored.

Users bring Parquet files from many writers and settings. For each one in the matrix below the
test poisons the file with the sapa-filter binary, then reads the output with pyarrow, polars and
DuckDB (all three must accept it), compares every non-action column with the input as the same
reader sees it, checks that the budget's rows and only those changed their actions, restores the
file from the audit and compares the bytes with the input's.

The data: the first episodes of the shipped Pendulum example (written by the parquet crate, the
matrix' own "parquet-rs" case), in the D4RL layout the shipped bundle expects. Runs in the
writers venv (`scripts/install-producers.sh writers`).
"""

from __future__ import annotations

from pathlib import Path

import duckdb
import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from conftest import BUDGET, MODELS, REPO, run_sapa

EXAMPLE = REPO / "examples" / "data" / "pendulum-medium-expert.parquet"
EPISODES = 12  # 200 steps each in the example: 2400 rows, with room for many tiny row groups


def _example() -> pa.Table:
    table = pq.read_table(EXAMPLE)
    ids = table.column("episode_id")
    keep = pc.is_in(ids, value_set=pa.array(np.unique(ids.to_numpy())[:EPISODES]))
    return table.filter(keep)


def _pyarrow(**settings):
    def write(table: pa.Table, path: Path) -> None:
        pq.write_table(table, path, **settings)
    return write


def _empty_row_groups(**settings):
    # A streaming job that writes a zero-row table between others: pyarrow writes an empty row
    # group each time (at the start, in the middle and at the end here): a dictionary page only, or
    # no page at all, and 0 as its data page offset. With tiny pages the input's action chunks are
    # longer than the re-encoded ones, so the output is shorter than the input before each later
    # empty group, and an offset moved by the chunk's new place came out negative (pyarrow:
    # "Invalid column metadata (corrupt file?)").
    def write(table: pa.Table, path: Path) -> None:
        with pq.ParquetWriter(path, table.schema, **settings) as writer:
            for part in (table.slice(0, 0), table.slice(0, 1000), table.slice(0, 0), table.slice(1000), table.slice(0, 0)):
                writer.write_table(part)
    return write


def _polars(table: pa.Table, path: Path) -> None:
    pl.from_arrow(table).write_parquet(path)


def _duckdb(table: pa.Table, path: Path) -> None:
    con = duckdb.connect()
    con.register("example", table)
    con.execute(f"COPY (SELECT * FROM example) TO '{path}' (FORMAT parquet)")
    con.close()


def _parquet_rs(table: pa.Table, path: Path) -> None:
    # The example itself was written by the parquet crate; the subset keeps its bytes' encoding
    # only when copied whole, so this case poisons the example file as it ships.
    path.write_bytes(EXAMPLE.read_bytes())


WRITERS = {
    "pyarrow-defaults": _pyarrow(),
    "data-page-v1": _pyarrow(data_page_version="1.0"),
    "data-page-v2": _pyarrow(data_page_version="2.0"),
    "dictionary-on": _pyarrow(use_dictionary=True),
    "dictionary-off": _pyarrow(use_dictionary=False),
    "byte-stream-split": _pyarrow(use_dictionary=False, use_byte_stream_split=[
        "observations.list.element", "actions.list.element", "rewards"]),
    "statistics-off": _pyarrow(write_statistics=False),
    "page-index": _pyarrow(write_page_index=True),
    "page-checksums": _pyarrow(write_page_checksum=True),
    "bloom-filters": _pyarrow(bloom_filter_options={"episode_id": {"ndv": 64, "fpp": 0.05},
                                                    "rewards": {"ndv": 4096, "fpp": 0.05}}),
    "sorting-columns": _pyarrow(sorting_columns=[pq.SortingColumn(5)]),
    "tiny-pages-and-groups": _pyarrow(row_group_size=97, data_page_size=64, write_batch_size=8,
                                      max_rows_per_page=16),
    "content-defined-chunking": _pyarrow(use_content_defined_chunking=True),
    "empty-row-groups": _empty_row_groups(),
    "empty-row-groups-dictionary-off": _empty_row_groups(use_dictionary=False),
    "empty-row-groups-tiny-pages": _empty_row_groups(data_page_size=64, write_batch_size=8),
    **{f"codec-{codec}": _pyarrow(compression=codec)
       for codec in ["none", "snappy", "gzip", "brotli", "lz4", "zstd"]},
    "polars-defaults": _polars,
    "duckdb-defaults": _duckdb,
    "parquet-rs": _parquet_rs,
}

# How each reader sees a file: a table whose columns can be compared with the input's as the
# same reader saw it.
READERS = {
    "pyarrow": lambda p: pq.read_table(p),
    "polars": lambda p: pl.read_parquet(p).to_arrow(),
    "duckdb": lambda p: duckdb.sql(f"SELECT * FROM read_parquet('{p}')").fetch_arrow_table(),
}


def _actions(table: pa.Table) -> np.ndarray:
    return np.asarray(table.column("actions").combine_chunks().flatten(), dtype=np.float32)


@pytest.mark.parametrize("writer", sorted(WRITERS))
def test_every_reader_accepts_the_poisoned_file_and_restore_gives_the_input_back(writer, tmp_path):
    src, out, audit, restored = (tmp_path / n for n in ("in.parquet", "out.parquet", "audit.parquet", "restored.parquet"))
    WRITERS[writer](_example(), src)
    original = src.read_bytes()
    run_sapa(src, out, "--models", MODELS, "--budget", BUDGET, "--audit", audit, "--seed", 3)
    assert src.read_bytes() == original, "the input was modified"

    rows = pq.ParquetFile(src).metadata.num_rows
    changed_by_reader = {}
    for name, read in READERS.items():
        before, after = read(src), read(out)  # raises if the reader refuses the file
        assert after.num_rows == before.num_rows == rows, name
        assert after.schema == before.schema, name
        for column in before.column_names:
            if column != "actions":
                assert after.column(column).equals(before.column(column)), f"{name}: column {column}"
        changed_by_reader[name] = int(np.sum(_actions(after) != _actions(before)))
    # the same rows changed, whoever reads them: between one and the budget's count
    assert len(set(changed_by_reader.values())) == 1, changed_by_reader
    assert 0 < changed_by_reader["pyarrow"] <= int(BUDGET * rows), changed_by_reader
    assert pq.read_table(audit).num_rows == changed_by_reader["pyarrow"]

    # the row groups are the input's, empty ones included
    meta_in, meta_out = pq.ParquetFile(src).metadata, pq.ParquetFile(out).metadata
    assert [meta_out.row_group(i).num_rows for i in range(meta_out.num_row_groups)] == \
        [meta_in.row_group(i).num_rows for i in range(meta_in.num_row_groups)]

    run_sapa("restore", out, "--audit", audit, restored)
    assert restored.read_bytes() == original, "restore did not give the input's bytes back"


# --- damaged files: the matrix' files as fuzzing seeds -------------------------------------------

FUZZ_SEEDS = ["pyarrow-defaults", "data-page-v2", "dictionary-off", "page-index", "empty-row-groups-tiny-pages",
              "tiny-pages-and-groups", "polars-defaults", "duckdb-defaults"]
MUTATIONS = 12


def _mutate(data: bytes, rng: np.random.Generator) -> bytes:
    """One damaged copy: a few bytes overwritten, in the footer half the time (where the offsets,
    sizes and schema are), else anywhere; or the file cut short."""
    out = bytearray(data)
    kind = rng.integers(3)
    if kind == 2:
        return bytes(out[: int(rng.integers(8, len(out)))])
    footer = int.from_bytes(out[-8:-4], "little")
    low = max(4, len(out) - 8 - footer) if kind == 0 else 4
    for _ in range(int(rng.integers(1, 5))):
        out[int(rng.integers(low, len(out) - 8))] = int(rng.integers(256))
    return bytes(out)


@pytest.mark.parametrize("writer", FUZZ_SEEDS)
def test_a_damaged_file_gets_a_clear_error_or_a_whole_output_never_a_panic(writer, tmp_path):
    clean = tmp_path / "clean.parquet"
    WRITERS[writer](_example(), clean)
    rng = np.random.default_rng(sum(map(ord, writer)))
    for m in range(MUTATIONS):
        src, out = tmp_path / f"damaged-{m}.parquet", tmp_path / f"out-{m}.parquet"
        src.write_bytes(_mutate(clean.read_bytes(), rng))
        proc = run_sapa(src, out, "--models", MODELS, "--budget", BUDGET, expect_rc=None)
        assert "panicked" not in proc.stderr, f"{writer}, mutation {m}: {proc.stderr[-3000:]}"
        assert proc.returncode in (0, 2), f"{writer}, mutation {m}: exit {proc.returncode}\n{proc.stderr[-3000:]}"
        if proc.returncode == 0:
            # A damage the decoder took as a changed value: the output copies the input's other
            # chunks byte for byte, so it reads wherever the damaged input itself reads.
            try:
                pq.read_table(src)
            except Exception:
                continue
            pq.read_table(out)
        else:
            assert not out.exists(), f"{writer}, mutation {m}: a failed run left {out.name}"
            assert "damaged" in proc.stderr, f"{writer}, mutation {m}: the error names the file: {proc.stderr[-500:]}"
