//! Stopping cleanly when a job manager or a user cancels a run (SIGTERM, SIGINT, SIGHUP).
//!
//! [`install`] (called by the commands that write a dataset) turns the first such signal into a
//! flag; the pipeline and `restore` poll it with [`check`] between batches and return
//! [`Error::Interrupted`], so the ordinary error path runs: workers stop, every temporary of the
//! run is dropped (and so removed), nothing reaches OUT, and `main` exits with 128 + the signal
//! number, as shells expect. A second signal ends the process at once, with the same status;
//! what that leaves behind (and a SIGKILL's) the next run into the same directory removes
//! ([`crate::output::remove_stale_temporaries`]). signal-hook does the async-signal-safe part.

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};

use crate::error::{Error, Result};

/// The signals that cancel a run.
pub const SIGNALS: [i32; 3] =
    [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT, signal_hook::consts::SIGHUP];

/// The first cancelling signal received (0: none).
static RECEIVED: OnceLock<Arc<AtomicUsize>> = OnceLock::new();

fn received() -> &'static Arc<AtomicUsize> {
    RECEIVED.get_or_init(|| Arc::new(AtomicUsize::new(0)))
}

/// Installs the handlers (once per process; later calls do nothing).
pub fn install() -> Result<()> {
    static INSTALLED: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    INSTALLED
        .get_or_init(|| {
            let seen = Arc::new(AtomicBool::new(false));
            for signal in SIGNALS {
                let status = 128 + signal;
                // Registered first, so it runs before the flag is set: a second signal exits now.
                signal_hook::flag::register_conditional_shutdown(signal, status, seen.clone())
                    .map_err(|e| e.to_string())?;
                signal_hook::flag::register(signal, seen.clone()).map_err(|e| e.to_string())?;
                signal_hook::flag::register_usize(signal, received().clone(), signal as usize)
                    .map_err(|e| e.to_string())?;
            }
            Ok(())
        })
        .clone()
        .map_err(|e| Error::Runtime(format!("cannot install signal handlers: {e}")))
}

/// `Err(Error::Interrupted)` once a cancelling signal has arrived; `output` is what the run was
/// writing (named in the message).
pub fn check(output: &Path) -> Result<()> {
    match received().load(Ordering::SeqCst) {
        0 => Ok(()),
        signal => Err(Error::Interrupted { signal: signal as i32, output: output.to_path_buf() }),
    }
}

/// Stops the running work as if `signal` had arrived, for a host that handles signals itself
/// (the Python module turns Ctrl-C into this): the next [`check`] returns `Err(Interrupted)`.
pub fn request(signal: i32) {
    received().store(signal as usize, Ordering::SeqCst);
}

/// Forgets a [`request`] once the interrupted work has stopped, so that the host's next run
/// starts afresh. (A real signal ends the process, which never needs this.)
pub fn clear() {
    received().store(0, Ordering::SeqCst);
}
