#!/usr/bin/env bash
# The project's test command (README "Set-up"): the Rust tests, then the evaluation harness's
# fast tests (eval/tests), the tests against the real dataset producers (tests/producers/) and
# the Python package's (python/tests), each Python suite in a venv outside the clone that its
# install script creates or reuses.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/sapa-filter/target}"
scripts/install-system-deps.sh
scripts/install-onnxruntime.sh
# The tree is rustfmt's (rustfmt.toml): a diff fails the run before anything is built. Then
# clippy with warnings denied, on the tests' feature set and on the Python module (both check
# builds: about 8 and 1 minutes the first time on 2 cores, seconds after).
cargo fmt --check
cargo clippy --locked --features ballista --lib --bins --tests -- -D warnings
cargo clippy --locked -p sapa-filter-python -- -D warnings

# The three venvs install beside the Rust build: a first install is mostly download (about
# 2.9 GB for eval's torch, 4.6 GB for LeRobot's), which the build's CPU work does not slow.
logs="$(mktemp -d)"
trap 'rm -rf "$logs"' EXIT
bash eval/install.sh >"$logs/eval.out" 2>"$logs/eval.err" & eval_install=$!
scripts/install-producers.sh all >"$logs/producers.out" 2>"$logs/producers.err" & producers_install=$!
venv_of() { # the path a finished install printed on its last line, or its log and a failure
  if wait "$1"; then tail -n "$3" "$logs/$2.out" | head -n 1; else cat "$logs/$2.err" >&2; return 1; fi
}

# One feature set for every cargo command below, so that they share one build: the default
# features plus the Ballista cluster engine (the cluster tests start real scheduler and executor
# processes on 127.0.0.1). The targets are the ones the tests run: the library's unit tests, the
# binary, the one integration-test binary, and the Pendulum example that eval/'s parity test
# runs as a plain binary; not the other examples and benches (bench/ builds those itself).
features=(--features ballista)
cargo test --locked --lib --bins --tests "${features[@]}"
cargo build --locked --example pendulum "${features[@]}"
export SAPA_FILTER="$CARGO_TARGET_DIR/debug/sapa-filter"

venv="$(venv_of "$eval_install" eval 1)"
"$venv/bin/python" -m pytest -q eval/tests
# The real dataset producers: Minari and LeRobot write datasets, the debug binary poisons and
# restores them, the producers read them back (`install-producers.sh all` prints minari's,
# lerobot's and the writers' venvs on its last three lines).
minari_venv="$(venv_of "$producers_install" producers 3)"
lerobot_venv="$(tail -n 2 "$logs/producers.out" | head -n 1)"
writers_venv="$(tail -n 1 "$logs/producers.out")"
"$minari_venv/bin/python" -m pytest -q tests/producers/test_minari.py
"$lerobot_venv/bin/python" -m pytest -q tests/producers/test_lerobot.py
# Trajectory-per-row files written by Hugging Face `datasets` (a dependency of LeRobot's venv).
"$lerobot_venv/bin/python" -m pytest -q tests/producers/test_trajectory_rows.py
# Files from every Parquet writer's settings (pyarrow, polars, DuckDB, the parquet crate): the
# output reads back in pyarrow, polars and DuckDB alike, and restores byte for byte.
"$writers_venv/bin/python" -m pytest -q tests/producers/test_writers.py
# The Python package (python/): maturin builds it into its own venv (after the Rust build, whose
# target directory it shares), and its tests compare it with the debug binary.
python_venv="$(scripts/install-python.sh | tail -n 1)"
"$python_venv/bin/python" -m pytest -q python/tests
