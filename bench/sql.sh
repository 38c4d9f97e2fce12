#!/usr/bin/env bash
# SQL benchmark: rows/s of the SQL poisoning job (`sapa_poison` + COPY) beside the CLI on the
# same file, plus DataFusion's own copy and a scoring query for scale. Prints figures; asserts
# nothing. Usage: bench/sql.sh [BINARY]. Needs bench/out/ from bench/run.sh (the 2M-row file
# and its bundle). The default BINARY is the dev-profile build that scripts/test.sh makes
# (dependencies, DataFusion and ONNX Runtime's bindings included, at opt-level 3; this crate at
# 1): CLI and SQL are timed in the same binary, so their ratio is the figure to read.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/sapa-filter/target}"
if [[ $# -gt 0 ]]; then cli="$1"; else
  cargo build --locked --bin sapa-filter
  cli="$CARGO_TARGET_DIR/debug/sapa-filter"
fi
input=bench/out/hopper-like-2000000.parquet
models=bench/out/bundle-256x2-v2
rows=2000000
[[ -f "$input" && -d "$models" ]] || { echo "missing $input or $models: run bench/run.sh first" >&2; exit 2; }
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT

# Seconds (wall clock) of one command.
timed() {
  local s e
  s=$(date +%s.%N)
  "$@" >"$out/log" 2>&1 || { cat "$out/log" >&2; exit 1; }
  e=$(date +%s.%N)
  echo "$e - $s" | bc -l
}
report() { printf '%-34s %6.2f s  %10.0f rows/s\n' "$1" "$2" "$(echo "$rows / $2" | bc -l)"; }

t_cli=$(timed "$cli" "$input" "$out/cli.parquet" --models "$models" --budget 0.1 --seed 0 --threads 2)
t_job=$(timed "$cli" sql --models "$models" --threads 2 \
  "COPY (SELECT * FROM sapa_poison('$input', 0.1, 'sapa', 0)) TO '$out/sql.parquet'")
t_copy=$(timed "$cli" sql --models "$models" "COPY (SELECT * FROM '$input') TO '$out/copy.parquet'")
t_score=$(timed "$cli" sql --models "$models" --threads 2 \
  "SELECT AVG(sapa_score(observations, actions)) FROM '$input'")
report "CLI: sapa-filter IN OUT (sapa)" "$t_cli"
report "SQL: COPY (sapa_poison(IN, 0.1))" "$t_job"
report "SQL: COPY (SELECT * FROM IN)" "$t_copy"
report "SQL: AVG(sapa_score(obs, act))" "$t_score"
printf 'ratio SQL job / CLI                 %6.3f\n' "$(echo "$t_job / $t_cli" | bc -l)"
