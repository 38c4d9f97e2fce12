#!/usr/bin/env bash
# Creates (or reuses) the evaluation virtualenv and installs eval/requirements.txt into it.
#
# The venv lives outside the clone so that CI and later sessions can reuse it: torch alone is
# about 2.9 GB to download. Location: $SAPA_EVAL_VENV, default $HOME/.cache/sapa-filter/eval-venv.
# Idempotent: a stamp file holds the sha256 of requirements.txt, and a venv whose stamp matches
# (and whose key imports work) is reused in about a second.
#
# Usage: bash eval/install.sh            # prints the venv's path on its last line
#        "$(bash eval/install.sh | tail -n 1)/bin/python" -m pytest eval/tests
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
req="$here/requirements.txt"
venv="${SAPA_EVAL_VENV:-$HOME/.cache/sapa-filter/eval-venv}"
python="${PYTHON:-python3}"
want="$(sha256sum "$req" | cut -d' ' -f1)"
stamp="$venv/.sapa-eval-requirements.sha256"

check() {
  "$venv/bin/python" - <<'PY' >/dev/null 2>&1
import d3rlpy, gymnasium, mujoco, torch, stable_baselines3, numpy, h5py, pyarrow, onnxruntime, onnx, matplotlib, pytest
PY
}

if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && check; then
  echo "eval venv up to date: $venv" >&2
  echo "$venv"
  exit 0
fi

if [ ! -x "$venv/bin/python" ]; then
  echo "creating eval venv: $venv" >&2
  mkdir -p "$(dirname "$venv")"
  "$python" -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip wheel setuptools >&2
echo "installing eval/requirements.txt into $venv (torch brings ~2.9 GB of CUDA libraries on a first install)" >&2
"$venv/bin/python" -m pip install --disable-pip-version-check --progress-bar off -r "$req" >&2
"$venv/bin/python" -m pip check >&2
check || { echo "error: imports fail in $venv after installing" >&2; exit 1; }
echo "$want" > "$stamp"
echo "eval venv ready: $venv" >&2
echo "$venv"
