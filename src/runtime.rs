//! Finding and loading ONNX Runtime.
//!
//! `ort` is built with `load-dynamic`, so the shared library is found at run time. `ort` panics
//! when a session is created without a loadable library, so we locate and load it ourselves first
//! and turn every failure into one message that says how to install it.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;

use crate::error::{Error, Result};

/// The ONNX Runtime release this build targets (`ort`'s `api-31`).
pub const ONNXRUNTIME_VERSION: &str = "1.31.1";

const INSTALL_HINT: &str = "install it with `scripts/install-onnxruntime.sh` (puts the PyPI wheel onnxruntime==1.31.1 into .ort/), \
or point ORT_DYLIB_PATH at libonnxruntime.so.1.31.1";

static ENVIRONMENT: OnceLock<std::result::Result<Environment, String>> = OnceLock::new();

/// The process-wide ONNX Runtime environment, loading the library on first use.
pub fn environment() -> Result<&'static Environment> {
    ENVIRONMENT
        .get_or_init(|| {
            let path = locate_library().ok_or_else(|| {
                format!("ONNX Runtime {ONNXRUNTIME_VERSION} not found; {INSTALL_HINT}")
            })?;
            tracing::debug!(path = %path.display(), "loading ONNX Runtime");
            let builder = ort::init_from(&path).map_err(|e| {
                format!("cannot load ONNX Runtime from {}: {e}; {INSTALL_HINT}", path.display())
            })?;
            builder
                .with_name("sapa-filter")
                .build()
                .map_err(|e| format!("cannot start ONNX Runtime: {e}"))
        })
        .as_ref()
        .map_err(|message| Error::Runtime(message.clone()))
}

/// Where the library is looked for, in order: `ORT_DYLIB_PATH`; `.ort/` of the project (found
/// from the current directory, the executable's directory and the source tree this binary was
/// built from, and their parents); the system's library path.
pub fn locate_library() -> Option<PathBuf> {
    if let Some(path) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        // An explicit path is used as given, even if missing: loading it then reports why.
        return Some(PathBuf::from(path));
    }
    let relative =
        Path::new(".ort/onnxruntime/capi").join(format!("libonnxruntime.so.{ONNXRUNTIME_VERSION}"));
    let mut roots: Vec<PathBuf> = Vec::new();
    if let Ok(dir) = std::env::current_dir() {
        roots.push(dir);
    }
    if let Some(dir) =
        std::env::current_exe().ok().and_then(|exe| exe.parent().map(Path::to_path_buf))
    {
        roots.push(dir);
    }
    roots.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")));
    for root in roots {
        for dir in root.ancestors() {
            let candidate = dir.join(&relative);
            if candidate.is_file() {
                return Some(candidate);
            }
        }
    }
    for dir in ["/usr/local/lib", "/usr/lib", "/usr/lib/x86_64-linux-gnu"] {
        for name in
            [format!("libonnxruntime.so.{ONNXRUNTIME_VERSION}"), "libonnxruntime.so".to_string()]
        {
            let candidate = Path::new(dir).join(name);
            if candidate.is_file() {
                return Some(candidate);
            }
        }
    }
    None
}

/// Keeps peak memory independent of the length of a run (call once, early: `main` does for the
/// streaming commands, not for `fit` and `audit`, which train networks; the Python module on import).
///
/// glibc serves large allocations with `mmap` and returns them on `free`, but after each such
/// free it raises its mmap threshold (up to 32 MiB), so later large buffers (the Parquet
/// writer's pages, model inputs) come from the heap, which fragments and seldom shrinks: peak
/// RSS then crept up with the number of row groups written. Pinning the threshold keeps it
/// bounded; 1 MiB was the fastest of the values measured (docs/benchmarks.md, "Design
/// figures"). It is what
/// `MALLOC_MMAP_THRESHOLD_` does, which is left alone if the user set it (to trade memory back
/// for speed, or the other way). Hand-written: the knob is one libc call, and no allocator crate
/// is needed for it.
pub const PINNED_MMAP_THRESHOLD: i32 = 1024 * 1024;

pub fn bound_heap_growth() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("MALLOC_MMAP_THRESHOLD_").is_none() {
        // SAFETY: mallopt only sets an allocator parameter, under glibc's own lock (MT-Safe).
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, PINNED_MMAP_THRESHOLD);
        }
    }
}
