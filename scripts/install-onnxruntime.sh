#!/usr/bin/env bash
# Installs ONNX Runtime's shared library into .ort/ (ignored by git).
#
# The `ort` crate is built with `load-dynamic`, so nothing is downloaded at build time; the
# library comes from the PyPI wheel `onnxruntime`, which ships libonnxruntime.so inside
# onnxruntime/capi/. sapa-filter looks for it here first (see src/runtime.rs).
set -euo pipefail
VERSION="${ORT_VERSION:-1.31.1}"
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="$root/.ort"
lib="$dest/onnxruntime/capi/libonnxruntime.so.$VERSION"
if [ -f "$lib" ]; then
  echo "ONNX Runtime $VERSION already installed: $lib"
  exit 0
fi
mkdir -p "$dest"
python3 -m pip install --quiet --disable-pip-version-check --no-deps --target "$dest" "onnxruntime==$VERSION"
[ -f "$lib" ] || { echo "error: $lib missing after installing the onnxruntime wheel" >&2; exit 1; }
echo "ONNX Runtime $VERSION installed: $lib"
