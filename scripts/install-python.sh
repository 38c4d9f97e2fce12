#!/usr/bin/env bash
# Builds the Python package `sapa_filter` (python/, maturin) and installs it into a venv outside
# the clone, with what its tests, example and benchmark use (python/requirements-test.txt,
# fully pinned). Prints the venv's path on its last line.
#
#   venv: $SAPA_PYTHON_VENV, default $HOME/.cache/sapa-filter/python-venv
#   "$(scripts/install-python.sh | tail -n 1)/bin/python" -m pytest python/tests
#
# As scripts/install-producers.sh does, a venv whose stamp (the sha256 of the requirements file)
# matches is reused. The package is rebuilt every time: maturin runs cargo on the shared target
# directory (CARGO_TARGET_DIR), in the dev profile (dependencies optimised, as the tests' binary
# is), so an unchanged tree costs seconds. A user installs it with `pip install ./python`
# (release profile).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/sapa-filter/target}"
python="${PYTHON:-python3}"
venv="${SAPA_PYTHON_VENV:-$HOME/.cache/sapa-filter/python-venv}"
req="$root/python/requirements-test.txt"
want="$(sha256sum "$req" | cut -d' ' -f1)"
stamp="$venv/.sapa-python-requirements.sha256"

if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x "$venv/bin/maturin" ]; then
  echo "python venv up to date: $venv" >&2
else
  if [ ! -x "$venv/bin/python" ]; then
    echo "creating python venv: $venv" >&2
    mkdir -p "$(dirname "$venv")"
    "$python" -m venv "$venv"
  fi
  rm -f "$stamp"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip wheel >&2
  echo "installing $req into $venv" >&2
  "$venv/bin/python" -m pip install --disable-pip-version-check --progress-bar off -r "$req" >&2
  "$venv/bin/python" -m pip check >&2
  echo "$want" >"$stamp"
fi

wheels="$(mktemp -d)"
trap 'rm -rf "$wheels"' EXIT
echo "building the sapa_filter wheel (maturin, dev profile, target $CARGO_TARGET_DIR)" >&2
"$venv/bin/maturin" build --quiet --locked --profile dev --manifest-path "$root/python/Cargo.toml" \
  --interpreter "$venv/bin/python" --out "$wheels" >&2
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps --force-reinstall "$wheels"/*.whl >&2
(cd "$wheels" && "$venv/bin/python" -c 'import sapa_filter; print("sapa_filter", sapa_filter.__version__, "from", sapa_filter.__file__)' >&2)
echo "$venv"
