#!/usr/bin/env bash
# Filter benchmark: throughput per stage and selector, model-time ratio, and peak RSS at 2M and
# 8M rows. Prints figures; asserts nothing. Usage: bench/run.sh [--threads N] [--selectors sapa,tss]
# Needs a release build (about 20 minutes from scratch on 2 cores) and ~1.5 GB in bench/out.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/sapa-filter/target}"
scripts/install-onnxruntime.sh >/dev/null
# Without the SQL layer: the filter does not use it, and a release build of DataFusion would
# add about 25 minutes on 2 cores (bench/sql.sh measures the SQL layer).
cargo build --release --locked --no-default-features --bin sapa-filter --example bench
bench="$CARGO_TARGET_DIR/release/examples/bench"
cli="$CARGO_TARGET_DIR/release/sapa-filter"
"$bench" --rows 2000000 "$@"
"$bench" --rows 8000000 --generate-only "$@"
# Of the bench's flags only --threads means something to the CLI.
cli_args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --threads) cli_args+=(--threads "$2"); shift 2 ;;
    --threads=*) cli_args+=("$1"); shift ;;
    *) shift ;;
  esac
done
for rows in 2000000 8000000; do
  out="bench/out/rss-$rows.parquet"
  rss=$( { /usr/bin/time -f "%M" "$cli" "bench/out/hopper-like-$rows.parquet" "$out" --models bench/out/bundle-256x2-v2 --force "${cli_args[@]}" 2>&1 >/dev/null; } | tail -n 1)
  echo "peak RSS     $rows rows: $((rss / 1024)) MiB"
  rm -f "$out"
done
