"""Writes the writer-settings matrix' files, small, as seeds of the Rust fuzz test.

  python tests/producers/make_writer_seeds.py tests/data/writers     # in the writers venv

Each file is what one case of test_writers.py writes, from the first 64 rows (two episodes of 32
steps) of the shipped example, so that the seeds stay a few kilobytes each. The files are
committed (tests/data/writers/); the fuzz test in tests/it/reliability.rs mutates each one.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_writers  # noqa: E402  (the matrix itself)


def small_example() -> pa.Table:
    table = test_writers._example()
    ids = table.column("episode_id").to_numpy()
    parts = [table.filter(pc.equal(table.column("episode_id"), pa.scalar(int(e)))).slice(0, 32) for e in sorted(set(ids))[:2]]
    return pa.concat_tables(parts)


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    table = small_example()
    for name, write in sorted(test_writers.WRITERS.items()):
        if name == "parquet-rs":  # the Rust test's own fixture is the parquet crate's file
            continue
        write(table, out / f"{name}.parquet")
        print(f"{name}: {(out / f'{name}.parquet').stat().st_size} bytes")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
