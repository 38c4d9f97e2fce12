//! The SAPA functions on an Apache DataFusion Ballista cluster (feature `ballista`,
//! docs/cluster.md).
//!
//! One binary plays the three parts: `sapa-filter cluster scheduler`, `sapa-filter cluster
//! executor` and the client `sapa-filter sql --engine ballista`. Every process loads the same
//! model bundle. A SAPA function travels inside the plan as its name plus a
//! [`FunctionKey`](crate::sql::FunctionKey) (the bundle's digests and the client's settings,
//! [`codec`]); the scheduler and the executors rebuild the function from that key over their own
//! copy of the bundle ([`catalog`]), and refuse a key whose digests differ from theirs.
//!
//! Ballista re-runs the tasks of an executor that disappears; our scheduler instead stops every
//! query that was running and fails it with the executor's name ([`strict`]), so that a job's
//! output is either the whole result or nothing (the client also stages COPY targets,
//! [`client`]).

pub mod catalog;
pub mod client;
pub mod codec;
pub mod executor;
pub mod poison;
pub mod positioned;
mod refused;
pub mod scheduler;
pub mod strict;

use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::time::Duration;

pub use catalog::{Catalog, Role};

use crate::error::{Error, Result};

/// The prefix of every line and message this module prints, so that tests and users can find
/// them among Ballista's own.
pub const TAG: &str = "sapa-cluster:";

/// The most useful text of a query error: our own `sapa-cluster:` message where one is buried in
/// Ballista's wrapping (which quotes it with `{:?}`, escaping its quotes), else the error itself.
pub fn explain(error: &datafusion::error::DataFusionError) -> String {
    let text = error.to_string();
    let Some(start) = text.find(TAG) else {
        return text;
    };
    let rest = &text[start..];
    // The message ends where the quoting that wrapped it resumes (our messages hold no quotes).
    let end = rest.find("\\\"").or_else(|| rest.find('"')).unwrap_or(rest.len());
    rest[..end].replace("\\\\", "\\").trim_end().to_string()
}

// What the scheduler, executor and client processes share.

/// A multi-threaded runtime as Ballista's own binaries build it (large stacks for deep plans).
pub(crate) fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_stack_size(32 << 20)
        .build()
        .map_err(|e| Error::Runtime(e.to_string()))
}

/// Resolves when the process gets SIGINT or SIGTERM.
pub(crate) async fn shutdown_signal() {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .expect("SIGTERM handler");
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
}

/// HOST:PORT as a socket address, or a usage error naming `what`.
pub(crate) fn socket_addr(text: &str, what: &str) -> Result<SocketAddr> {
    text.to_socket_addrs()
        .ok()
        .and_then(|mut a| a.next())
        .ok_or_else(|| Error::Usage(format!("{what} must be HOST:PORT, got '{text}'")))
}

/// Fails fast, by name, when nothing listens at the scheduler's address (Ballista would report
/// only "Could not connect to scheduler").
pub(crate) fn check_reachable(addr: SocketAddr) -> Result<()> {
    TcpStream::connect_timeout(&addr, Duration::from_secs(5))
        .map(drop)
        .map_err(|e| Error::Usage(format!("{TAG} cannot reach the scheduler at {addr}: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explain_cuts_our_message_out_of_ballistas_wrapping() {
        let inner = datafusion::error::DataFusionError::Execution(
            "Job abc failed: Job failed due to stage 2 failed: Task failed due to runtime execution error: Execution(\"sapa-cluster: executor e2 (127.0.0.1:5) loaded bundle b\")".into(),
        );
        assert_eq!(explain(&inner), "sapa-cluster: executor e2 (127.0.0.1:5) loaded bundle b");
        let plain = datafusion::error::DataFusionError::Plan("no such table".into());
        assert_eq!(explain(&plain), plain.to_string());
    }
}
