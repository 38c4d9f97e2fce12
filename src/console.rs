//! Lines on stdout, for every command that prints results (`--json` summaries, `audit`'s report,
//! `sql`'s tables, the cluster's status lines). A closed pipe (`| head`) ends the output quietly:
//! whoever closed it has read what they wanted. `println!` would panic there instead.

use std::io::Write;

/// One line (or block) on stdout, flushed; a broken pipe is ignored, other errors are reported
/// once on stderr.
pub fn print_line(text: &str) {
    let mut out = std::io::stdout().lock();
    if let Err(e) = writeln!(out, "{text}").and_then(|_| out.flush())
        && e.kind() != std::io::ErrorKind::BrokenPipe
    {
        eprintln!("error: writing to stdout: {e}");
    }
}
