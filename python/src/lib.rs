//! `sapa_filter._native`: the Rust half of the Python package `sapa_filter`.
//!
//! The Python half (`python/sapa_filter/__init__.py`) turns keyword arguments into the command
//! line's flags, so that every function has the CLI's names, defaults and checks: they are parsed
//! here by the CLI's own parser and run by the library's [`sapa_filter::cli::execute`], which is
//! what the binary runs. What only this module does:
//!
//! - [`run`] releases the GIL while the work runs on its own thread, and checks Python's signals
//!   every 100 ms: Ctrl-C (or any exception a signal handler raises) asks the work to stop
//!   ([`sapa_filter::interrupt::request`]), waits for it to remove what it had written, and
//!   raises the exception. The library's own signal handlers are never installed: Python's stay.
//! - [`spool`] writes any Arrow stream (an object with `__arrow_c_stream__`) to a Parquet file
//!   batch by batch, so that in-memory data goes through exactly the pipeline of a file (the
//!   budget carried in file order, two-pass dataset scope) with memory bounded by a batch.
//! - Errors become the exception classes of `sapa_filter.errors`, with the file, row and column.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use arrow::array::RecordBatchReader;
use arrow::ffi_stream::ArrowArrayStreamReader;
use arrow::pyarrow::FromPyArrow;
use clap::{CommandFactory, Parser, ValueEnum};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use sapa_filter::Error;
use sapa_filter::cli::Cli;
use sapa_filter::io::layout::LayoutPreset;

/// How often a running call looks at Python's signals.
const SIGNAL_POLL: Duration = Duration::from_millis(100);

/// The signal a Python-side interruption is reported as (SIGINT: what Ctrl-C sends).
const SIGINT: i32 = 2;

/// Runs `work` on a thread of its own with the GIL released, polling Python's signals; see the
/// module's documentation.
fn interruptible<T: Send>(
    py: Python<'_>,
    work: impl FnOnce() -> sapa_filter::Result<T> + Send,
) -> PyResult<T> {
    let done = AtomicBool::new(false);
    let (result, interruption) = std::thread::scope(|scope| {
        let handle = scope.spawn(|| {
            let result = work();
            done.store(true, Ordering::SeqCst);
            result
        });
        let mut interruption: Option<PyErr> = None;
        while !done.load(Ordering::SeqCst) {
            py.detach(|| wait_until(&done, SIGNAL_POLL));
            if interruption.is_none()
                && let Err(raised) = py.check_signals()
            {
                sapa_filter::interrupt::request(SIGINT);
                interruption = Some(raised);
            }
        }
        // Joined without the GIL: dropping the work's Arrow stream may call back into Python.
        let result = py.detach(|| handle.join());
        (result, interruption)
    });
    sapa_filter::interrupt::clear();
    let result = match result {
        Ok(result) => result,
        Err(_) => {
            return Err(pyo3::exceptions::PyRuntimeError::new_err(
                "sapa_filter: the native work panicked (a bug: please report it)",
            ));
        }
    };
    // The user's Ctrl-C wins over whatever the stopped work returned.
    if let Some(raised) = interruption {
        return Err(raised);
    }
    result.map_err(|e| to_python_error(py, &e))
}

fn wait_until(done: &AtomicBool, most: Duration) {
    let step = Duration::from_millis(5);
    let mut waited = Duration::ZERO;
    while waited < most && !done.load(Ordering::SeqCst) {
        std::thread::sleep(step);
        waited += step;
    }
}

/// The library's error as an instance of `sapa_filter.errors`' classes.
fn to_python_error(py: Python<'_>, error: &Error) -> PyErr {
    let raised = || -> PyResult<PyErr> {
        let kwargs = PyDict::new(py);
        let class = match error {
            Error::Data { path, row, column, .. } => {
                kwargs.set_item("file", path)?;
                kwargs.set_item("row", row)?;
                kwargs.set_item("column", column)?;
                "InputError"
            }
            Error::File { path, .. } | Error::Io { path, .. } | Error::Parquet { path, .. } => {
                kwargs.set_item("file", path)?;
                "InputError"
            }
            Error::Arrow { .. } => "InputError",
            Error::Bundle { path, .. } => {
                kwargs.set_item("file", path)?;
                "ModelError"
            }
            Error::Runtime(_) => "ModelError",
            Error::Usage(_) => "UsageError",
            Error::Training(_) => "TrainingError",
            Error::Interrupted { signal, output } => {
                kwargs.set_item("signal", signal)?;
                kwargs.set_item("file", output)?;
                "Interrupted"
            }
        };
        let class = py.import("sapa_filter.errors")?.getattr(class)?;
        Ok(PyErr::from_value(class.call((error.to_string(),), Some(&kwargs))?))
    };
    raised().unwrap_or_else(|failed| failed)
}

fn usage_error(py: Python<'_>, message: String) -> PyErr {
    to_python_error(py, &Error::Usage(message))
}

/// Runs a command line (without the program's name, e.g. `["in.parquet", "out.parquet",
/// "--models", "m", "--json"]`) and returns its summary as JSON text: what the binary prints
/// with `--json`. `progress`: draw the progress bars (on a terminal).
#[pyfunction]
fn run(py: Python<'_>, argv: Vec<String>, progress: bool) -> PyResult<String> {
    let cli = Cli::try_parse_from(std::iter::once("sapa-filter".to_string()).chain(argv))
        .map_err(|e| usage_error(py, e.render().to_string().trim_end().to_string()))?;
    sapa_filter::progress::set_silent(!progress);
    let summary = interruptible(py, move || sapa_filter::cli::execute(cli))?;
    Ok(summary.to_string())
}

/// Writes `data` (any object with `__arrow_c_stream__`: a pyarrow Table or RecordBatchReader, a
/// polars DataFrame, a DuckDB result, ...) to a new Parquet file at `path`, batch by batch, in
/// row groups of at most `rows_per_group` rows; returns the rows written. The file is Snappy
/// compressed: it is read once, by the filter, right after.
#[pyfunction]
fn spool(
    py: Python<'_>,
    data: &Bound<'_, PyAny>,
    path: PathBuf,
    rows_per_group: usize,
) -> PyResult<u64> {
    let stream = ArrowArrayStreamReader::from_pyarrow_bound(data)?;
    interruptible(py, move || write_stream(stream, &path, rows_per_group.max(1)))
}

fn write_stream(
    stream: ArrowArrayStreamReader,
    path: &Path,
    rows_per_group: usize,
) -> sapa_filter::Result<u64> {
    let schema = stream.schema();
    let file = File::create_new(path).map_err(|e| Error::io(path, e))?;
    let properties = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_max_row_group_row_count(Some(rows_per_group))
        .build();
    let mut writer = ArrowWriter::try_new(file, Arc::clone(&schema), Some(properties))
        .map_err(|e| Error::parquet(path, e))?;
    let mut rows = 0u64;
    for batch in stream {
        sapa_filter::interrupt::check(path)?;
        let batch = batch.map_err(|e| Error::arrow("reading the Arrow stream", e))?;
        rows += batch.num_rows() as u64;
        writer.write(&batch).map_err(|e| Error::parquet(path, e))?;
    }
    writer.close().map_err(|e| Error::parquet(path, e))?;
    Ok(rows)
}

/// The shards of a dataset (a file, a directory or a glob) in the order the filter reads them,
/// as paths: how the poisoned data of a directory is streamed back.
#[pyfunction]
#[pyo3(signature = (path, layout = None))]
fn shards(py: Python<'_>, path: PathBuf, layout: Option<&str>) -> PyResult<Vec<PathBuf>> {
    let preset = match layout {
        None => LayoutPreset::default(),
        Some(name) => LayoutPreset::from_str(name, true)
            .map_err(|_| usage_error(py, format!("unknown layout '{name}'")))?,
    };
    let listed = sapa_filter::io::reader::list_shards(&path, &preset.roles())
        .map_err(|e| to_python_error(py, &e))?;
    Ok(listed.into_iter().map(|shard| shard.path).collect())
}

/// A bundle's manifest (`bundle.json`, with its digest), checked as the filter loads it, as
/// JSON text.
#[pyfunction]
fn bundle(py: Python<'_>, path: PathBuf) -> PyResult<String> {
    let loaded = sapa_filter::bundle::load(&path).map_err(|e| to_python_error(py, &e))?;
    Ok(serde_json::to_string(&loaded.manifest).expect("a manifest serialises"))
}

/// Each flag's default value, as the command line's parser has it: `command` is None for the
/// filter, else a subcommand's name. What the Python signatures' defaults are tested against.
#[pyfunction]
#[pyo3(signature = (command = None))]
fn defaults<'py>(py: Python<'py>, command: Option<&str>) -> PyResult<Bound<'py, PyDict>> {
    let root = Cli::command();
    let parsed = match command {
        None => &root,
        Some(name) => root
            .find_subcommand(name)
            .ok_or_else(|| usage_error(py, format!("no command '{name}'")))?,
    };
    let out = PyDict::new(py);
    for arg in parsed.get_arguments() {
        let values: Vec<String> =
            arg.get_default_values().iter().map(|v| v.to_string_lossy().into_owned()).collect();
        if !values.is_empty() {
            out.set_item(arg.get_id().as_str(), PyList::new(py, values)?)?;
        }
    }
    Ok(out)
}

#[pymodule]
fn _native(module: &Bound<'_, PyModule>) -> PyResult<()> {
    // As the binary does for its streaming commands: glibc's mmap threshold pinned (unless the
    // user set MALLOC_MMAP_THRESHOLD_), so that peak memory does not creep up with the row groups
    // written; it lowered `poison(path)`'s peak RSS (docs/benchmarks.md, "Python"). mallopt is
    // safe with the interpreter's threads running.
    sapa_filter::runtime::bound_heap_growth();
    module.add_function(wrap_pyfunction!(run, module)?)?;
    module.add_function(wrap_pyfunction!(spool, module)?)?;
    module.add_function(wrap_pyfunction!(shards, module)?)?;
    module.add_function(wrap_pyfunction!(bundle, module)?)?;
    module.add_function(wrap_pyfunction!(defaults, module)?)?;
    module.add("ONNXRUNTIME_VERSION", sapa_filter::runtime::ONNXRUNTIME_VERSION)?;
    Ok(())
}
