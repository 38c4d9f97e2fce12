#!/usr/bin/env bash
# Defenders benchmark: `sapa-filter audit` with every defender on 2M Hopper-sized rows (11-dim
# observations, 3-dim actions), the truth from the audit file, then `defend` on the same data.
# Prints wall-clock seconds and peak RSS per step; asserts nothing. Target:
# audit with all defenders under 3 minutes on 2 cores. Usage: bench/defenders.sh [--rows N]
# Needs the release build that bench/run.sh uses and ~0.6 GB in bench/out.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/sapa-filter/target}"
rows=2000000
if [ "${1:-}" = "--rows" ]; then rows="$2"; fi
scripts/install-onnxruntime.sh >/dev/null
cargo build --release --locked --no-default-features --bin sapa-filter --example bench
bench="$CARGO_TARGET_DIR/release/examples/bench"
cli="$CARGO_TARGET_DIR/release/sapa-filter"
"$bench" --rows "$rows" --generate-only
data="bench/out/hopper-like-$rows.parquet"
poisoned="bench/out/defenders-poisoned-$rows.parquet"
audit="bench/out/defenders-poisoned-$rows.audit.parquet"
"$cli" "$data" "$poisoned" --models bench/out/bundle-256x2-v2 --audit "$audit" --force 2>/dev/null
timed() { # label, command...
  local label="$1"; shift
  local secs kib
  /usr/bin/time -o bench/out/.time -f "%e %M" "$@" >/dev/null 2>bench/out/.stderr
  read -r secs kib < bench/out/.time
  printf '%-38s %7.1f s  peak RSS %5d MiB\n' "$label" "$secs" "$((kib / 1024))"
}
echo "sapa-filter audit on $rows rows (obs 11, act 3), 2 cores, default settings:"
timed "audit, all defenders" "$cli" audit "$poisoned" --audit-file "$audit"
for d in density jerk inverse-dynamics supervised; do
  timed "audit --defenders $d" "$cli" audit "$poisoned" --audit-file "$audit" --defenders "$d"
done
timed "defend --detector inverse-dynamics" "$cli" defend "$poisoned" bench/out/defended.parquet --detector inverse-dynamics --drop 0.1 --force
"$cli" audit "$poisoned" --audit-file "$audit" 2>/dev/null | sed -n '1,9p'
rm -f bench/out/defended.parquet
