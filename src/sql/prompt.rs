//! `sapa-filter sql`: register the tables, then run the given statements or an interactive
//! prompt (rustyline) over a session with the SAPA functions.

use std::path::PathBuf;

use datafusion::prelude::SessionContext;

use super::{SqlOptions, session};
use crate::bundle::LoadedBundle;
use crate::error::{Error, Result};

/// What to run: tables to register (`NAME=PATH`), then `statements`, or the prompt when `None`.
pub struct SqlJob {
    pub tables: Vec<String>,
    pub statements: Option<String>,
}

/// Runs a job and prints each statement's result as a table.
pub fn run(bundle: LoadedBundle, options: SqlOptions, job: SqlJob) -> Result<()> {
    let ctx = session::new_session(bundle, options, None)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::Runtime(e.to_string()))?;
    let sql_error = |e: datafusion::error::DataFusionError| Error::Usage(format!("SQL: {e}"));
    runtime.block_on(async {
        session::register_table_args(&ctx, &job.tables, false, sql_error).await?;
        let Some(text) = job.statements else {
            return repl(&ctx).await;
        };
        let results = session::run_statements(&ctx, &text).await.map_err(sql_error)?;
        session::print_results(&results).map_err(sql_error)
    })
}

/// The interactive prompt: statements end with ';', history in ~/.sapa_filter_history.
async fn repl(ctx: &SessionContext) -> Result<()> {
    use rustyline::error::ReadlineError;
    let mut editor = rustyline::DefaultEditor::new().map_err(|e| Error::Runtime(e.to_string()))?;
    let history = std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".sapa_filter_history"));
    if let Some(h) = &history {
        let _ = editor.load_history(h);
    }
    eprintln!(
        "sapa-filter SQL: end statements with ';', Ctrl-D to quit. Functions: sapa_score, sapa_shapley, sapa_tss, sapa_rewrite, sapa_poison."
    );
    let mut buffer = String::new();
    loop {
        let prompt = if buffer.is_empty() { "sapa> " } else { "  ... " };
        match editor.readline(prompt) {
            Ok(line) => {
                buffer.push_str(&line);
                buffer.push('\n');
                if !line.trim_end().ends_with(';') {
                    continue;
                }
                let _ = editor.add_history_entry(buffer.trim());
                match session::run_statements(ctx, &buffer).await {
                    Ok(results) => {
                        for batches in results {
                            match session::format(&batches) {
                                Ok(t) if !t.is_empty() => crate::console::print_line(&t),
                                Ok(_) => {}
                                Err(e) => eprintln!("error: {e}"),
                            }
                        }
                    }
                    Err(e) => eprintln!("error: {e}"),
                }
                buffer.clear();
            }
            Err(ReadlineError::Interrupted) => buffer.clear(),
            Err(ReadlineError::Eof) => break,
            Err(e) => return Err(Error::Runtime(e.to_string())),
        }
    }
    if let Some(h) = &history {
        let _ = editor.save_history(h);
    }
    Ok(())
}
