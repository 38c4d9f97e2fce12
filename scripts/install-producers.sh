#!/usr/bin/env bash
# Creates (or reuses) the virtualenvs of the real dataset producers that tests/producers/ runs
# against: minari 0.5.4 and lerobot 0.4.4. lerobot pins torch < 2.11 (it resolves to torch 2.10,
# the eval venv has 2.15) and gymnasium >= 1.1.1 (minari's venv and eval's use 1.0.0), so each
# producer has a venv of its own, installed from a fully pinned requirements file:
#   minari:  tests/producers/requirements-minari.txt   venv $SAPA_MINARI_VENV,  default $HOME/.cache/sapa-filter/minari-venv
#   lerobot: tests/producers/requirements-lerobot.txt  venv $SAPA_LEROBOT_VENV, default $HOME/.cache/sapa-filter/lerobot-venv
#   writers: tests/producers/requirements-writers.txt  venv $SAPA_WRITERS_VENV, default $HOME/.cache/sapa-filter/writers-venv
#            (pyarrow, polars and DuckDB: the Parquet writer-settings matrix, tests/producers/test_writers.py)
# Modelled on eval/install.sh: the venvs live outside the clone so that CI and later sessions can
# reuse them, and a stamp file in each holds the sha256 of its requirements file: a venv whose
# stamp matches (and whose key modules are all there) is reused in about a second. After an
# install it runs `pip check` and imports the producer's modules for real.
#
# First installs measured here (2 cores, Python 3.11.7, empty pip cache: PIP_NO_CACHE_DIR=1,
# a Rust build running beside it), December 2026:
#   minari:  63 s, about 215 MB downloaded (jaxlib 85 MB, pyarrow, scipy 35 MB, numpy, h5py, ...),
#            865 MB installed.
#   lerobot: 391 s, about 4.6 GB downloaded in 118 wheels (torch 2.10 with its CUDA libraries is
#            most of it; also triton 188 MB, rerun-sdk 99 MB, opencv, av, wandb, ...), 8.3 GB
#            installed, 119 packages.
# Reuse (stamp matches, modules present): under 0.1 s each. The full imports after an install
# take about 5 s (minari: jax) and 12 s (lerobot: torch, datasets) on 2 busy cores.
#
# Usage: scripts/install-producers.sh minari    # prints the minari venv's path on its last line
#        scripts/install-producers.sh lerobot   # prints the lerobot venv's path on its last line
#        scripts/install-producers.sh all       # all three; the last three lines are minari's, lerobot's and writers' paths
#        "$(scripts/install-producers.sh minari | tail -n 1)/bin/python" -m pytest tests/producers/test_minari.py
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
reqdir="$(cd "$here/../tests/producers" && pwd)"
python="${PYTHON:-python3}"

# The modules each venv must have: checked by location on reuse (fast), imported after an install.
modules_minari="minari gymnasium jax jaxlib numpy pyarrow h5py PIL pytest"
modules_lerobot="lerobot torch datasets huggingface_hub numpy pyarrow pytest"
modules_writers="pyarrow polars duckdb numpy pytest"
# What a real import must do after an install: what the tests use.
import_minari='import minari, gymnasium, jax.tree_util, numpy, pyarrow.parquet, h5py, PIL.Image, pytest
from minari import DataCollector
import minari.dataset._storages.arrow_storage, minari.dataset._storages.hdf5_storage
assert minari.__version__ == "0.5.4", minari.__version__'
import_lerobot='import lerobot, torch, datasets, numpy, pyarrow.parquet, pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from importlib.metadata import version
assert version("lerobot") == "0.4.4", version("lerobot")'
import_writers='import pyarrow.parquet, polars, duckdb, numpy, pytest'

install_one() {
  local name="$1" venv req want stamp modules imports
  case "$name" in
    minari) venv="${SAPA_MINARI_VENV:-$HOME/.cache/sapa-filter/minari-venv}"; modules="$modules_minari"; imports="$import_minari" ;;
    lerobot) venv="${SAPA_LEROBOT_VENV:-$HOME/.cache/sapa-filter/lerobot-venv}"; modules="$modules_lerobot"; imports="$import_lerobot" ;;
    writers) venv="${SAPA_WRITERS_VENV:-$HOME/.cache/sapa-filter/writers-venv}"; modules="$modules_writers"; imports="$import_writers" ;;
  esac
  req="$reqdir/requirements-$name.txt"
  want="$(sha256sum "$req" | cut -d' ' -f1)"
  stamp="$venv/.sapa-$name-requirements.sha256"

  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x "$venv/bin/python" ] \
    && "$venv/bin/python" -c 'import importlib.util, sys; sys.exit(any(importlib.util.find_spec(m) is None for m in sys.argv[1:]))' $modules >/dev/null 2>&1; then
    echo "$name venv up to date: $venv" >&2
    echo "$venv"
    return 0
  fi

  if [ ! -x "$venv/bin/python" ]; then
    echo "creating $name venv: $venv" >&2
    mkdir -p "$(dirname "$venv")"
    "$python" -m venv "$venv"
  fi
  rm -f "$stamp"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip wheel >&2
  if [ "$name" = lerobot ]; then
    echo "installing $req into $venv (torch 2.10 brings ~3.5 GB of CUDA libraries on a first install)" >&2
  else
    echo "installing $req into $venv" >&2
  fi
  "$venv/bin/python" -m pip install --disable-pip-version-check --progress-bar off -r "$req" >&2
  "$venv/bin/python" -m pip check >&2
  "$venv/bin/python" -W ignore -c "$imports" >&2 || { echo "error: imports fail in $venv after installing" >&2; exit 1; }
  echo "$want" > "$stamp"
  echo "$name venv ready: $venv" >&2
  echo "$venv"
}

case "${1:-}" in
  minari | lerobot | writers) install_one "$1" ;;
  all) m="$(install_one minari)"; l="$(install_one lerobot)"; w="$(install_one writers)"; echo "$m"; echo "$l"; echo "$w" ;;
  *) echo "usage: $0 minari|lerobot|writers|all" >&2; exit 64 ;;
esac
