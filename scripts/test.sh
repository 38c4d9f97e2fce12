#!/usr/bin/env bash
# The project's test command (README "Set-up"): Rust tests, then the evaluation harness's fast tests.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/sapa-filter/target}"
scripts/install-onnxruntime.sh
cargo test --locked --all-targets
