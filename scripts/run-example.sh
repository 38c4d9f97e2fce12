#!/usr/bin/env bash
# The main job on the shipped example data and bundle (README "Set-up"):
# (dev profile: dependencies are optimised there too, and it shares the test build)
# poisons examples/data/pendulum-medium-expert.parquet with models/pendulum.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/sapa-filter/target}"
scripts/install-system-deps.sh
scripts/install-onnxruntime.sh
mkdir -p examples/out
cargo run --locked --features ballista --bin sapa-filter -- \
  examples/data/pendulum-medium-expert.parquet examples/out/pendulum-poisoned.parquet \
  --models models/pendulum --selector sapa --budget 0.1 --seed 0 \
  --audit examples/out/pendulum-audit.parquet --force "$@"
