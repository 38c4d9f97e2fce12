#!/usr/bin/env bash
# Do two sapa-filter binaries write the same bytes? Runs a fixed set of poisonings (every
# selector, the box and flip rewrites, dataset scope with odd batch sizes, end-marker data, a
# two-shard directory with --jobs 2) and restores with each, then compares every file.
# Usage: bench/compare-outputs.sh BINARY_A BINARY_B   (e.g. the release builds of two commits)
# Needs the eval venv (pyarrow) for the end-marker and shard-directory inputs.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
[ $# -eq 2 ] || { echo "usage: $0 BINARY_A BINARY_B" >&2; exit 2; }
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
py="$(bash eval/install.sh | tail -n 1)/bin/python"
mkdir -p "$work/data/shards/sub"
"$py" - "$work/data" <<'PY'
import sys, pyarrow.parquet as pq
out = sys.argv[1]
t = pq.read_table("examples/data/pendulum-medium-expert.parquet")
pq.write_table(t.drop(["episode_id"]), f"{out}/ends.parquet", row_group_size=7000)
ids = t["episode_id"].to_numpy()
starts = [i for i in range(1, len(ids)) if ids[i] != ids[i - 1]]
cut = starts[len(starts) // 2]
pq.write_table(t.slice(0, cut), f"{out}/shards/a.parquet")
pq.write_table(t.slice(cut).drop(["episode_id"]), f"{out}/shards/sub/b.parquet", compression="zstd")
PY
runs() {
  local bin="$1" out="$2" ex=examples/data/pendulum-medium-expert.parquet m=models/pendulum d="$work/data"
  mkdir -p "$out"
  run() { local name="$1"; shift; "$bin" "$@" --models "$m" --audit "$out/$name.audit.parquet" >/dev/null 2>&1 || echo "$name failed" >>"$out/failures.txt"; }
  for sel in sapa tss random advantage rf-advantage riql-random riql-adversarial; do
    run "ex-$sel" "$ex" "$out/ex-$sel.parquet" --selector "$sel" --seed 3
  done
  for rw in box flip; do run "ex-sapa-$rw" "$ex" "$out/ex-sapa-$rw.parquet" --rewrite "$rw" --seed 1; done
  run ex-dataset "$ex" "$out/ex-dataset.parquet" --scope dataset --budget 0.05 --threads 1 --batch-size 777
  run ends "$d/ends.parquet" "$out/ends.parquet" --seed 2 --rewrite box
  run shards "$d/shards" "$out/shards" --seed 4 --jobs 2
  run shards-random "$d/shards" "$out/shards-random" --selector random --scope dataset
  "$bin" restore "$out/shards" --audit "$out/shards.audit.parquet" "$out/shards-restored" >/dev/null 2>&1 || echo "restore failed" >>"$out/failures.txt"
  "$bin" --selector riql-random --scope dataset "$ex" "$out/refused.parquet" --models "$m" 2>"$out/refusal.txt" || true
}
runs "$1" "$work/a"
runs "$2" "$work/b"
echo "$(find "$work/a" -type f | wc -l) files each"
if diff -r "$work/a" "$work/b"; then echo "identical"; else echo "DIFFERENT"; exit 1; fi
