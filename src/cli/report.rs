//! How a command tells what it did: lines for people on stderr, or (`--json`) one JSON object on
//! stdout for scripts and job schedulers; with `-q`, nothing but errors.

use serde_json::Value;

/// The reporting mode every command shares (the global `--json` and `-q` flags).
#[derive(Clone, Copy, Debug, Default)]
pub struct Report {
    pub json: bool,
    pub quiet: bool,
}

impl Report {
    /// A line for people, on stderr; none with `--json` or `-q`.
    pub fn line(&self, text: impl AsRef<str>) {
        if !self.json && !self.quiet {
            eprintln!("{}", text.as_ref());
        }
    }
}

pub use crate::console::print_line as print_stdout;

/// `extra`'s keys added to `summary` where it has none of its own.
pub fn merged(mut summary: Value, extra: Option<Value>) -> Value {
    if let (Some(object), Some(Value::Object(extra))) = (summary.as_object_mut(), extra) {
        for (key, value) in extra {
            object.entry(key).or_insert(value);
        }
    }
    summary
}

/// Seconds since `started`, to the millisecond.
pub fn seconds(started: std::time::Instant) -> f64 {
    (started.elapsed().as_secs_f64() * 1000.0).round() / 1000.0
}
