#!/usr/bin/env bash
# Cluster benchmark (docs/cluster.md): the same 2M-row poisoning job in one process
# (`sapa-filter sql`) and on a 2-executor Ballista cluster on this machine (`--engine ballista`),
# rows/s of each and their ratio. On 2 cores the cluster cannot be faster: the ratio is its
# overhead (plan shipping, shuffles through Arrow Flight, one writer for COPY). Prints figures;
# asserts nothing. Usage: bench/cluster.sh [BINARY]. Needs bench/out/ from bench/run.sh (the
# 2M-row file and its bundle) and the eval venv (pyarrow, to add the `step` column the
# plain-SQL attack orders by). The default BINARY is the dev build with `--features ballista`
# that scripts/test.sh makes; all jobs run in that one binary.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/sapa-filter/target}"
if [[ $# -gt 0 ]]; then cli="$(realpath "$1")"; else
  cargo build --locked --features ballista --bin sapa-filter
  cli="$CARGO_TARGET_DIR/debug/sapa-filter"
fi
source_file=bench/out/hopper-like-2000000.parquet
models="$root/bench/out/bundle-256x2-v2"
rows=2000000
[[ -f "$source_file" && -d "$models" ]] || { echo "missing $source_file or $models: run bench/run.sh first" >&2; exit 2; }
out=$(mktemp -d)
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; rm -rf "$out"; }
trap cleanup EXIT

# The bench file plus `step` (position within the episode, in file order).
input="$root/bench/out/hopper-like-2000000-steps.parquet"
if [[ ! -f "$input" ]]; then
  venv="$(bash eval/install.sh | tail -n 1)"
  "$venv/bin/python" - "$source_file" "$input" <<'PY'
import sys, numpy as np, pyarrow as pa, pyarrow.parquet as pq
t = pq.read_table(sys.argv[1])
ids = t.column("episode_id").to_numpy()
starts = np.r_[True, ids[1:] != ids[:-1]]
idx = np.arange(len(ids))
step = idx - np.maximum.accumulate(np.where(starts, idx, 0))
pq.write_table(t.append_column("step", pa.array(step, pa.int64())), sys.argv[2])
PY
fi

timed() {
  local s e
  s=$(date +%s.%N)
  "$@" >"$out/log" 2>&1 || { cat "$out/log" >&2; exit 1; }
  e=$(date +%s.%N)
  echo "$e - $s" | bc -l
}
report() { printf '%-46s %7.2f s  %10.0f rows/s\n' "$1" "$2" "$(echo "$rows / $2" | bc -l)"; }
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }

plain="WITH scored AS (SELECT *, sapa_shapley(sapa_score(observations, actions)) OVER (PARTITION BY episode_id ORDER BY step) AS phi, sapa_tie(episode_id, step) AS tie FROM steps),
 episodes AS (SELECT episode_id, COUNT(*) AS len FROM steps GROUP BY episode_id),
 shares AS (SELECT episode_id, FLOOR(0.1 * SUM(len) OVER (ORDER BY episode_id) + 1e-9) - FLOOR(0.1 * (SUM(len) OVER (ORDER BY episode_id) - len) + 1e-9) AS share FROM episodes),
 ranked AS (SELECT scored.*, share, ROW_NUMBER() OVER (PARTITION BY scored.episode_id ORDER BY phi DESC, tie DESC, step) AS r FROM scored JOIN shares ON scored.episode_id = shares.episode_id)
 SELECT episode_id, step, CASE WHEN r <= share THEN sapa_rewrite(observations, episode_id, step) ELSE actions END AS actions FROM ranked ORDER BY episode_id, step"

# Local: the plain-SQL attack, and sapa_poison (which runs the filter itself).
t_local_plain=$(timed "$cli" sql --models "$models" --threads 2 --table "steps=$input" "COPY ($plain) TO '$out/local-plain.parquet'")
t_local_poison=$(timed "$cli" sql --models "$models" --threads 2 "COPY (SELECT * FROM sapa_poison('$input', 0.1, 'sapa', 0)) TO '$out/local-poison.parquet'")

# The cluster: a scheduler and two executors, one task and one model thread each.
"$cli" cluster scheduler --bind 127.0.0.1:0 --models "$models" >"$out/scheduler.log" 2>&1 &
pids+=($!)
for _ in $(seq 600); do grep -q "listening on" "$out/scheduler.log" && break; sleep 0.1; done
addr=$(grep -o "listening on [0-9.:]*" "$out/scheduler.log" | awk '{print $3}')
for id in e1 e2; do
  "$cli" cluster executor --scheduler "$addr" --models "$models" --id "$id" --concurrency 1 --threads 1 \
    --bind "127.0.0.1:$(free_port)" --grpc-port "$(free_port)" --work-dir "$out/$id" >"$out/$id.log" 2>&1 &
  pids+=($!)
  mkdir -p "$out/$id"
done
for _ in $(seq 600); do [[ $(grep -c "registered" "$out/scheduler.log") -ge 2 ]] && break; sleep 0.1; done
client=("$cli" sql --engine ballista --scheduler "df://$addr" --models "$models")
t_cluster_plain=$(timed "${client[@]}" --table "steps=$input" "COPY ($plain) TO '$out/cluster-plain.parquet'")
t_cluster_poison=$(timed "${client[@]}" "COPY (SELECT * FROM sapa_poison('$input', 0.1, 'sapa', 0)) TO '$out/cluster-poison.parquet'")

report "local: COPY (plain-SQL attack)" "$t_local_plain"
report "local: COPY (sapa_poison, the filter)" "$t_local_poison"
report "cluster, 2 executors: COPY (plain-SQL attack)" "$t_cluster_plain"
report "cluster, 2 executors: COPY (sapa_poison)" "$t_cluster_poison"
printf 'ratio cluster / local, plain-SQL attack        %6.3f\n' "$(echo "$t_cluster_plain / $t_local_plain" | bc -l)"
printf 'ratio cluster sapa_poison / local sapa_poison  %6.3f\n' "$(echo "$t_cluster_poison / $t_local_poison" | bc -l)"
# The same job on both engines: rows, and rows whose action differs (expected 0).
"$cli" sql "SELECT (SELECT COUNT(*) FROM '$out/cluster-plain.parquet') AS cluster_rows, (SELECT COUNT(*) FROM '$out/local-plain.parquet') AS local_rows,
  (SELECT COUNT(*) FROM '$out/cluster-plain.parquet' c JOIN '$out/local-plain.parquet' l ON c.episode_id = l.episode_id AND c.step = l.step WHERE c.actions <> l.actions) AS plain_actions_differing,
  (SELECT COUNT(*) FROM '$out/cluster-poison.parquet' c JOIN '$out/local-poison.parquet' l ON c.episode_id = l.episode_id AND c.step = l.step WHERE c.actions <> l.actions) AS poison_actions_differing"
