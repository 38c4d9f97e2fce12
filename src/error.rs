//! One error type for the library. Every variant carries enough context (file, row, column,
//! bundle) to be printed as a single message by `main` and acted on by a user.

use std::path::{Path, PathBuf};

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Bad data at a known place: the message names the file, the row and the column.
    #[error("{}: row {row}, column '{column}': {message}", path.display())]
    Data { path: PathBuf, row: u64, column: String, message: String },

    /// A problem with a whole input or output file (unreadable, wrong schema, already exists).
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },

    /// A model bundle that is missing, malformed or does not fit the data.
    #[error("model bundle {}: {message}", path.display())]
    Bundle { path: PathBuf, message: String },

    /// ONNX Runtime could not be loaded, or a model failed to run.
    #[error("{0}")]
    Runtime(String),

    /// Arguments that contradict each other or are out of range.
    #[error("{0}")]
    Usage(String),

    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },

    #[error("{}: {source}", path.display())]
    Parquet { path: PathBuf, source: parquet::errors::ParquetError },

    #[error("{context}: {source}")]
    Arrow { context: String, source: arrow::error::ArrowError },

    #[error("training failed: {0}")]
    Training(String),

    /// A cancelling signal arrived (see the `interrupt` module); the run removed what it had written.
    #[error("interrupted by {}: nothing written to {}", signal_name(*signal), output.display())]
    Interrupted { signal: i32, output: PathBuf },
}

impl Error {
    pub fn data(path: &Path, row: u64, column: &str, message: impl Into<String>) -> Self {
        Error::Data {
            path: path.to_path_buf(),
            row,
            column: column.to_string(),
            message: message.into(),
        }
    }

    pub fn file(path: &Path, message: impl Into<String>) -> Self {
        Error::File { path: path.to_path_buf(), message: message.into() }
    }

    pub fn bundle(path: &Path, message: impl Into<String>) -> Self {
        Error::Bundle { path: path.to_path_buf(), message: message.into() }
    }

    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io { path: path.to_path_buf(), source }
    }

    pub fn parquet(path: &Path, source: parquet::errors::ParquetError) -> Self {
        Error::Parquet { path: path.to_path_buf(), source }
    }

    pub fn arrow(context: impl Into<String>, source: arrow::error::ArrowError) -> Self {
        Error::Arrow { context: context.into(), source }
    }
}

/// A signal's conventional name, for messages.
pub fn signal_name(signal: i32) -> String {
    signal_hook::low_level::signal_name(signal)
        .map_or_else(|| format!("signal {signal}"), str::to_string)
}

impl Error {
    /// The process exit status for this error: 128 + the signal for an interrupted run, else 2.
    pub fn exit_code(&self) -> i32 {
        match self {
            Error::Interrupted { signal, .. } => 128 + signal,
            _ => 2,
        }
    }
}

impl From<ort::Error> for Error {
    fn from(e: ort::Error) -> Self {
        Error::Runtime(format!("ONNX Runtime: {e}"))
    }
}

impl From<candle_core::Error> for Error {
    fn from(e: candle_core::Error) -> Self {
        Error::Training(e.to_string())
    }
}
