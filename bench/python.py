"""The Python package against the command line, in one sitting: rows/s and peak RSS.

    python bench/python.py [--rows 2000000] [--rounds 3]

Three ways to poison the same rows (the example data tiled to --rows rows, new episode ids per
copy), each run in a fresh process so that its peak RSS is its own, alternating in rounds:

- cli:    the sapa-filter binary on the Parquet file, with --audit as the package always writes
          one ($SAPA_FILTER, else the target directory's);
- path:   sapa_filter.poison(path, output=...): the same file through the package;
- reader: sapa_filter.poison(reader, output=...): a pyarrow RecordBatchReader whose batches are
          made on the fly (the data never exists whole in memory), written to a temporary
          Parquet file and then poisoned as a file.

Prints one line per run and the medians; the figures go to docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "examples" / "data" / "pendulum-medium-expert.parquet"
MODELS = ROOT / "models" / "pendulum"
BATCH_ROWS = 8192


def tiled_batches(rows: int):
    """The example's rows repeated until `rows`, each copy with its own episode ids, as batches."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    base = pq.read_table(DATA).combine_chunks()
    made, copy = 0, 0
    while made < rows:
        part = base.slice(0, min(base.num_rows, rows - made))
        ids = pc.add(part.column("episode_id"), copy * 1_000_000)
        part = part.set_column(part.schema.get_field_index("episode_id"), "episode_id", ids)
        yield from part.to_batches(max_chunksize=BATCH_ROWS)
        made += part.num_rows
        copy += 1


def one(mode: str, rows: int, source: str, out: str) -> None:
    """Runs one measured poisoning in this process and prints a JSON line."""
    started = time.perf_counter()
    if mode == "cli":
        binary = os.environ.get("SAPA_FILTER") or str(
            Path(os.environ.get("CARGO_TARGET_DIR", Path.home() / ".cache/sapa-filter/target"))
            / "debug"
            / "sapa-filter"
        )
        # With an audit file, as the package always writes one (it returns the audit rows).
        audit = str(Path(out).with_suffix(".audit.parquet"))
        subprocess.run(
            [binary, source, out, "--models", str(MODELS), "--audit", audit, "--force", "-q"],
            check=True,
        )
        peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    else:
        import pyarrow as pa
        import pyarrow.parquet as pq

        import sapa_filter

        if mode == "path":
            data = source
        else:
            schema = pq.read_schema(DATA)
            data = pa.RecordBatchReader.from_batches(schema, tiled_batches(rows))
        sapa_filter.poison(data, models=MODELS, output=out, force=True)
        peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    seconds = time.perf_counter() - started
    print(json.dumps({"mode": mode, "rows": rows, "seconds": seconds, "peak_rss_mib": peak_kib / 1024}))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rows", type=int, default=2_000_000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--modes", default="cli,path,reader", help="comma-separated")
    parser.add_argument("--one", nargs=4, metavar=("MODE", "ROWS", "SOURCE", "OUT"))
    args = parser.parse_args()
    if args.one:
        mode, rows, source, out = args.one
        one(mode, int(rows), source, out)
        return
    import pyarrow.parquet as pq

    with tempfile.TemporaryDirectory(prefix="sapa-bench-") as scratch:
        source = Path(scratch) / "tiled.parquet"
        batches = tiled_batches(args.rows)
        first = next(batches)
        with pq.ParquetWriter(source, first.schema, compression="zstd") as writer:
            writer.write_batch(first)
            for batch in batches:
                writer.write_batch(batch)
        print(f"{args.rows} rows in {source.stat().st_size / 2**20:.1f} MiB; python {sys.version.split()[0]}")
        results: dict[str, list[dict]] = {mode: [] for mode in args.modes.split(",")}
        for round_ in range(args.rounds):
            for mode in results:
                out = Path(scratch) / f"out-{mode}.parquet"
                done = subprocess.run(
                    [sys.executable, __file__, "--one", mode, str(args.rows), str(source), str(out)],
                    check=True,
                    capture_output=True,
                    text=True,
                )
                line = json.loads(done.stdout.strip().splitlines()[-1])
                results[mode].append(line)
                print(
                    f"round {round_ + 1} {mode:>6}: {line['seconds']:6.2f} s, "
                    f"{args.rows / line['seconds']:9.0f} rows/s, peak RSS {line['peak_rss_mib']:6.0f} MiB"
                )
        cli = statistics.median(r["seconds"] for r in results[next(iter(results))])
        for mode, runs in results.items():
            seconds = statistics.median(r["seconds"] for r in runs)
            peak = max(r["peak_rss_mib"] for r in runs)
            print(
                f"median {mode:>6}: {seconds:6.2f} s, {args.rows / seconds:9.0f} rows/s, "
                f"{seconds / cli:5.2f} x the first mode's time; peak RSS at most {peak:.0f} MiB"
            )


if __name__ == "__main__":
    main()
