#!/usr/bin/env bash
# Do two sapa-filter binaries write the same bytes? Runs a fixed set of poisonings (every
# selector, every rewrite, every proposal with each objective, the presets, dataset scope with odd
# batch sizes, end-marker data, a two-shard directory with --jobs 2, Minari's HDF5 storage and a
# trajectory-per-row file) and restores with each, then compares every file.
# Usage: bench/compare-outputs.sh BINARY_A BINARY_B   (e.g. the release builds of two commits;
# built with `--features hdf5` for the HDF5 case, which otherwise fails alike in both).
# Needs the eval venv (pyarrow, h5py) for the derived inputs.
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
# The first 40 episodes as Minari's HDF5 storage and as one row per episode (nested lists).
import os, h5py, numpy as np, pyarrow as pa
obs = np.stack(t["observations"].to_numpy(zero_copy_only=False))
act = np.stack(t["actions"].to_numpy(zero_copy_only=False))
rew = t["rewards"].to_numpy()
bounds = [0] + starts[:40]
os.makedirs(f"{out}/minari/data")
with h5py.File(f"{out}/minari/data/main_data.hdf5", "w") as f:
    for e, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
        g = f.create_group(f"episode_{e}")
        g.create_dataset("observations", data=np.concatenate([obs[a:b], obs[b - 1:b]]))
        g.create_dataset("actions", data=act[a:b])
        g.create_dataset("rewards", data=rew[a:b].astype(np.float64))
        g.create_dataset("terminations", data=np.zeros(b - a, bool))
        g.create_dataset("truncations", data=np.arange(b - a) == b - a - 1)
        g.attrs["total_steps"] = b - a
rows = {"observations": [obs[a:b].tolist() for a, b in zip(bounds[:-1], bounds[1:])],
        "actions": [act[a:b].tolist() for a, b in zip(bounds[:-1], bounds[1:])],
        "rewards": [rew[a:b].tolist() for a, b in zip(bounds[:-1], bounds[1:])],
        "dones": [[i == b - a - 1 for i in range(b - a)] for a, b in zip(bounds[:-1], bounds[1:])]}
pq.write_table(pa.table(rows), f"{out}/rows.parquet")
PY
runs() {
  local bin="$1" out="$2" ex=examples/data/pendulum-medium-expert.parquet m=models/pendulum d="$work/data"
  mkdir -p "$out"
  run() { local name="$1"; shift; "$bin" "$@" --models "$m" --audit "$out/$name.audit.parquet" >/dev/null 2>&1 || echo "$name failed" >>"$out/failures.txt"; }
  for sel in sapa tss random advantage rf-advantage riql-random riql-adversarial; do
    run "ex-$sel" "$ex" "$out/ex-$sel.parquet" --selector "$sel" --seed 3
  done
  run ex-region "$ex" "$out/ex-region.parquet" --selector region --seed 3
  for rw in box flip remap; do run "ex-sapa-$rw" "$ex" "$out/ex-sapa-$rw.parquet" --rewrite "$rw" --seed 1; done
  for prop in cvae neighbours nudge; do
    for obj in score value; do
      run "ex-$prop-$obj" "$ex" "$out/ex-$prop-$obj.parquet" --propose "$prop" --objective "$obj" --seed 5
    done
  done
  # The presets' settings spelled out (so that a binary from before a preset existed runs them too).
  run ex-paper "$ex" "$out/ex-paper.parquet" --preset paper
  run ex-transplant "$ex" "$out/ex-transplant.parquet" --selector rf-advantage --propose neighbours --objective value
  run ex-region-remap "$ex" "$out/ex-region-remap.parquet" --selector region --rewrite remap --objective value --corruption-range 1.0
  run minari "$d/minari/data" "$out/minari" --layout minari --seed 6
  run rows "$d/rows.parquet" "$out/rows.parquet" --layout trajectory-rows --seed 7
  "$bin" restore "$out/rows.parquet" --audit "$out/rows.audit.parquet" "$out/rows-restored.parquet" >/dev/null 2>&1 || echo "rows restore failed" >>"$out/failures.txt"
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
for side in a b; do [ -f "$work/$side/failures.txt" ] && { echo "$side:"; cat "$work/$side/failures.txt"; }; done
if diff -r "$work/a" "$work/b"; then echo "identical"; else echo "DIFFERENT"; exit 1; fi
