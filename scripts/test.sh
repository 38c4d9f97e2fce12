#!/usr/bin/env bash
# The project's test command (README "Set-up"): the Rust tests, then the evaluation harness's
# fast tests (eval/tests, in the venv that eval/install.sh creates or reuses).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/sapa-filter/target}"
scripts/install-system-deps.sh
scripts/install-onnxruntime.sh
# One feature set for every cargo command below, so that they share one build: the default
# features plus the Ballista cluster engine (tests/cluster.rs starts real scheduler and executor
# processes on 127.0.0.1).
features=(--features ballista)
cargo test --locked --all-targets "${features[@]}"
# eval/'s parity test runs the Rust Pendulum simulator (examples/pendulum.rs) as a plain binary.
cargo build --locked --examples "${features[@]}"
venv="$(bash eval/install.sh | tail -n 1)"
"$venv/bin/python" -m pytest -q eval/tests
# The real dataset producers (tests/producers/): Minari and LeRobot write datasets, the debug
# binary poisons and restores them, the producers read them back (each in its own venv, outside
# the clone like eval's; a first LeRobot install downloads about 4.6 GB in about 6.5 minutes).
cargo build --locked --bin sapa-filter "${features[@]}"
export SAPA_FILTER="$CARGO_TARGET_DIR/debug/sapa-filter"
minari_venv="$(scripts/install-producers.sh minari | tail -n 1)"
"$minari_venv/bin/python" -m pytest -q tests/producers/test_minari.py
lerobot_venv="$(scripts/install-producers.sh lerobot | tail -n 1)"
"$lerobot_venv/bin/python" -m pytest -q tests/producers/test_lerobot.py
# Trajectory-per-row files written by Hugging Face `datasets` (a dependency of LeRobot's venv).
"$lerobot_venv/bin/python" -m pytest -q tests/producers/test_trajectory_rows.py
