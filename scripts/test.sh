#!/usr/bin/env bash
# The project's test command (README "Set-up"): the Rust tests, then the evaluation harness's
# fast tests (eval/tests, in the venv that eval/install.sh creates or reuses).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/sapa-filter/target}"
scripts/install-onnxruntime.sh
cargo test --locked --all-targets
# eval/'s parity test runs the Rust Pendulum simulator (examples/pendulum.rs) as a plain binary.
cargo build --locked --examples
venv="$(bash eval/install.sh | tail -n 1)"
"$venv/bin/python" -m pytest -q eval/tests
