"""Where the native module finds ONNX Runtime's library.

The Rust side loads ``libonnxruntime.so`` at run time (the ``ort`` crate's ``load-dynamic``)
from ``ORT_DYLIB_PATH``. The package depends on the ``onnxruntime`` wheel, which ships the
library in ``onnxruntime/capi/``: unless the user set ``ORT_DYLIB_PATH``, it is pointed there
(found without importing onnxruntime). Without either, the native module looks where the
command line looks (``.ort/`` of a source checkout, then the system's library directories).
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

ONNXRUNTIME_VERSION = "1.31.1"


def find_onnxruntime() -> Path | None:
    """Sets ``ORT_DYLIB_PATH`` to the onnxruntime wheel's library if it is unset and the wheel
    is installed; returns the library used (None: left to the native search)."""
    if os.environ.get("ORT_DYLIB_PATH"):
        return Path(os.environ["ORT_DYLIB_PATH"])
    spec = importlib.util.find_spec("onnxruntime")
    for location in (spec.submodule_search_locations or []) if spec else []:
        library = Path(location) / "capi" / f"libonnxruntime.so.{ONNXRUNTIME_VERSION}"
        if library.is_file():
            os.environ["ORT_DYLIB_PATH"] = str(library)
            return library
    return None
