//! The `sapa-filter` binary: parse arguments, set up logging, run, and turn any error into
//! one message and exit code 2 (128 + the signal for an interrupted run). All work lives in the
//! library.

use clap::Parser;

fn main() {
    let cli = sapa_filter::cli::Cli::parse();
    // The streaming commands pin glibc's mmap threshold (flat memory over long runs); training
    // does not: candle's activations sit near any fixed threshold, and crossing it made fit's
    // critic several times slower (docs/benchmarks.md, "Design figures").
    if !matches!(
        cli.command,
        Some(sapa_filter::cli::Command::Fit(_) | sapa_filter::cli::Command::Audit(_))
    ) {
        sapa_filter::runtime::bound_heap_growth();
    }
    if cli.quiet || cli.json {
        sapa_filter::progress::silence();
    }
    let level = match (cli.quiet, cli.verbose) {
        (true, _) => "error",
        (false, 0) => "warn",
        (false, 1) => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new(format!("sapa_filter={level},ort=warn"))
    });
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
    if let Err(error) = sapa_filter::cli::run(cli) {
        match error {
            sapa_filter::Error::Interrupted { .. } => eprintln!("{error}"),
            _ => eprintln!("error: {error}"),
        }
        std::process::exit(error.exit_code());
    }
}
