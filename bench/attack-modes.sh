#!/usr/bin/env bash
# Attack v2's modes on the example data: each run's summary, then the defenders' AUCs, as one
# markdown table (docs/attack.md, "Measured on the example data"). Prints figures, asserts
# nothing; about 50 s per mode on 2 cores. Usage: bench/attack-modes.sh [--models DIR]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/sapa-filter/target}"
scripts/install-onnxruntime.sh >/dev/null
cargo build --locked --bin sapa-filter 2>/dev/null
cli="$CARGO_TARGET_DIR/debug/sapa-filter"
data=examples/data/pendulum-medium-expert.parquet
out=bench/out/attack-modes
mkdir -p "$out"
modes=(
  "paper|--preset paper"
  "advantage|--score advantage"
  "neighbours-value|--propose neighbours --objective value"
  "neighbours-score|--propose neighbours --objective score"
  "cvae-value|--propose cvae --objective value"
  "cvae-score|--propose cvae --objective score"
  "advantage-neighbours-value|--score advantage --propose neighbours"
  "random-neighbours-value|--selector random --propose neighbours"
  "random-cvae|--selector random"
)
for entry in "${modes[@]}"; do
  name="${entry%%|*}"
  # shellcheck disable=SC2086
  "$cli" "$data" "$out/$name.parquet" --force "$@" ${entry#*|} > "$out/$name.run.log" 2>&1
  "$cli" audit "$data" "$out/$name.parquet" "$@" --defenders density,jerk,inverse-dynamics,supervised --json > "$out/$name.audit.json" 2> "$out/$name.audit.log"
done
python3 - "$out" "${modes[@]%%|*}" <<'PY'
import json, pathlib, re, sys
out = pathlib.Path(sys.argv[1])
print("| run | changed rows | F before -> after | objective before -> after | implausible | density | jerk | inverse dyn. | supervised | state-only |")
print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
for name in sys.argv[2:]:
    d = json.loads((out / f"{name}.audit.json").read_text())
    log = (out / f"{name}.run.log").read_text()
    f = re.search(r"scorer value of rewritten rows: ([-\d.]+) before, ([-\d.]+) after", log)
    o = re.search(r"mean objective \(([^)]+)\) of rewritten rows: ([-\d.]+) before, ([-\d.]+) after", log)
    p = re.search(r"behaviour model: ([\d.]+)%", log)
    auc = {x["defender"]: x["separation"] for x in d["defenders"]}
    obj = f"{o.group(2)} -> {o.group(3)} ({o.group(1)})" if o else "-"
    cells = " | ".join(f"{auc.get(k, float('nan')):.3f}" for k in ["density", "jerk", "inverse-dynamics", "supervised", "supervised-state-only"])
    print(f"| {name} | {d['changed_rows']} | {f.group(1)} -> {f.group(2)} | {obj} | {p.group(1) if p else '-'} % | {cells} |")
PY
