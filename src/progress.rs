//! Progress bars (indicatif) shared by the long-running commands. They draw only on a terminal,
//! so logs, pipes and CI stay clean; `-q` and `--json` turn them off everywhere ([`silence`]).

use std::sync::atomic::{AtomicBool, Ordering};

use indicatif::{ProgressBar, ProgressStyle};

static SILENT: AtomicBool = AtomicBool::new(false);

/// From now on every bar of this process is hidden.
pub fn silence() {
    set_silent(true);
}

/// Hides (or shows again) the bars drawn from now on: an embedding host's switch (the Python
/// module's `progress=`).
pub fn set_silent(silent: bool) {
    SILENT.store(silent, Ordering::Relaxed);
}

fn bar(len: u64) -> ProgressBar {
    if SILENT.load(Ordering::Relaxed) { ProgressBar::hidden() } else { ProgressBar::new(len) }
}

pub fn stage(len: u64, label: &str) -> ProgressBar {
    let bar = bar(len);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>12.bold} [{bar:30}] {pos}/{len} {msg} ({elapsed})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_prefix(label.to_string());
    bar
}

pub fn rows(len: u64) -> ProgressBar {
    let bar = bar(len);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>12.bold} [{bar:30}] {human_pos}/{human_len} rows ({per_sec}, eta {eta}) {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_prefix("poisoning");
    bar
}
