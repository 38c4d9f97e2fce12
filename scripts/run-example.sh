#!/usr/bin/env bash
# The main job on the shipped example data and bundle (README "Set-up"):
# poisons examples/data/pendulum-medium-expert.parquet with models/pendulum.
# It builds the filter's core only (dev profile, dependencies optimised; Minari's HDF5 storage on,
# the SQL layer and the cluster off): the filter needs neither DataFusion nor Ballista, so a first
# poisoned file does not wait for them. scripts/test.sh builds those beside it in the same
# target directory.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/sapa-filter/target}"
scripts/install-system-deps.sh
scripts/install-onnxruntime.sh
mkdir -p examples/out
cargo run --locked --no-default-features --features hdf5 --bin sapa-filter -- \
  examples/data/pendulum-medium-expert.parquet examples/out/pendulum-poisoned.parquet \
  --models models/pendulum --selector sapa --budget 0.1 --seed 0 \
  --audit examples/out/pendulum-audit.parquet --force "$@"
