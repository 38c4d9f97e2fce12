//! The SQL layer (feature `sql`): sqllogictest files under tests/sql/, the physical plan of the
//! window function, and equivalence with the CLI.

use std::path::{Path, PathBuf};

use crate::common::*;
use arrow::array::AsArray;
use datafusion::prelude::SessionContext;
use sapa_filter::pipeline::AttackSettings;
use sapa_filter::sql::{SqlOptions, session};
use sqllogictest::{DBOutput, DefaultColumnType};

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread().enable_all().build().unwrap()
}

fn session_with_tables(dir: &Path) -> SessionContext {
    let bundle = sapa_filter::bundle::load(&shipped_bundle()).unwrap();
    let ctx = session::new_session(bundle, SqlOptions::default(), Some(1)).unwrap();
    let steps = example_with_steps(dir);
    futures_lite(session::register_table(&ctx, "steps", &steps));
    ctx
}

/// Runs a future to completion on a fresh runtime (tables are registered outside async tests).
fn futures_lite<F: std::future::Future<Output = datafusion::error::Result<()>>>(f: F) {
    runtime().block_on(f).unwrap()
}

struct Db {
    ctx: SessionContext,
}

#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct DbError(String);

#[async_trait::async_trait]
impl sqllogictest::AsyncDB for Db {
    type Error = DbError;
    type ColumnType = DefaultColumnType;

    async fn run(&mut self, sql: &str) -> Result<DBOutput<DefaultColumnType>, DbError> {
        let results =
            session::run_statements(&self.ctx, sql).await.map_err(|e| DbError(e.to_string()))?;
        let batches = results.into_iter().last().unwrap_or_default();
        let columns = batches.first().map_or(0, |b| b.num_columns());
        let mut rows = Vec::new();
        for batch in &batches {
            let formatters: Vec<_> = batch
                .columns()
                .iter()
                .map(|c| {
                    arrow::util::display::ArrayFormatter::try_new(
                        c.as_ref(),
                        &arrow::util::display::FormatOptions::default().with_null("NULL"),
                    )
                    .unwrap()
                })
                .collect();
            for r in 0..batch.num_rows() {
                rows.push(formatters.iter().map(|f| f.value(r).to_string()).collect());
            }
        }
        Ok(DBOutput::Rows { types: vec![DefaultColumnType::Any; columns], rows })
    }

    async fn shutdown(&mut self) {}
}

#[test]
fn sqllogictest_files_pass() {
    let dir = tempfile::tempdir().unwrap();
    let files: Vec<PathBuf> = glob::glob(&format!("{}/tests/sql/*.slt", repo().display()))
        .unwrap()
        .map(|p| p.unwrap())
        .collect();
    assert!(!files.is_empty());
    for file in files {
        let ctx = session_with_tables(dir.path());
        let mut runner = sqllogictest::Runner::new(move || {
            let ctx = ctx.clone();
            async move { Ok(Db { ctx }) }
        });
        runtime()
            .block_on(runner.run_file_async(&file))
            .unwrap_or_else(|e| panic!("{}: {e}", file.display()));
    }
}

#[test]
fn shapley_window_plans_bounded_execution() {
    let dir = tempfile::tempdir().unwrap();
    let ctx = session_with_tables(dir.path());
    let plan = runtime()
        .block_on(session::run_statements(
            &ctx,
            "EXPLAIN SELECT sapa_shapley(sapa_score(observations, actions)) OVER (PARTITION BY episode_id ORDER BY step) FROM steps",
        ))
        .unwrap();
    let text = session::format(&plan[0]).unwrap();
    assert!(text.contains("BoundedWindowAggExec"), "{text}");
}

#[test]
fn sql_functions_agree_with_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let ctx = session_with_tables(dir.path());
    let steps = dir.path().join("steps.parquet");
    // The CLI on the same file, with an audit of what it rewrote.
    let (cli_out, audit) = (dir.path().join("cli.parquet"), dir.path().join("audit.parquet"));
    sapa()
        .arg(&steps)
        .arg(&cli_out)
        .args(["--seed", "0", "--audit"])
        .arg(&audit)
        .assert()
        .success();
    let audit = read(&audit);
    let rows =
        audit.column_by_name("row").unwrap().as_primitive::<arrow::datatypes::UInt64Type>().clone();
    let rank = audit
        .column_by_name("rank")
        .unwrap()
        .as_primitive::<arrow::datatypes::Float64Type>()
        .clone();
    let new_action = vectors(&audit, "new_action");

    // phi and the rewrite, row by row, in file order.
    let sql = "SELECT sapa_shapley(sapa_score(observations, actions)) OVER (PARTITION BY episode_id ORDER BY step) AS phi, \
               sapa_rewrite(observations, episode_id, step) AS rewrite, episode_id, step FROM steps ORDER BY episode_id, step";
    let batches = runtime().block_on(session::run_statements(&ctx, sql)).unwrap().remove(0);
    let table = arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap();
    let phi = table.column(0).as_primitive::<arrow::datatypes::Float64Type>();
    let rewrite = vectors(&table, "rewrite");
    for i in 0..rows.len() {
        let r = rows.value(i) as usize;
        assert!(
            (phi.value(r) - rank.value(i)).abs() < 1e-9,
            "row {r}: phi {} vs CLI {}",
            phi.value(r),
            rank.value(i)
        );
        assert_eq!(
            rewrite[r] as f32, new_action[i] as f32,
            "row {r}: sapa_rewrite equals the CLI's choice"
        );
    }

    // The whole attack in plain SQL (docs/sql.md): score, phi, each episode's share of the budget
    // carried in file order (SPEC 4), ties by sapa_tie, rewrite.
    let plain = "WITH scored AS (SELECT *, sapa_shapley(sapa_score(observations, actions)) OVER (PARTITION BY episode_id ORDER BY step) AS phi FROM steps), \
                 episodes AS (SELECT episode_id, COUNT(*) AS len FROM steps GROUP BY episode_id), \
                 shares AS (SELECT episode_id, FLOOR(0.1 * SUM(len) OVER (ORDER BY episode_id) + 1e-9) - FLOOR(0.1 * (SUM(len) OVER (ORDER BY episode_id) - len) + 1e-9) AS share FROM episodes), \
                 ranked AS (SELECT scored.*, share, ROW_NUMBER() OVER (PARTITION BY scored.episode_id ORDER BY phi DESC, sapa_tie(scored.episode_id, step) DESC, step) AS r FROM scored JOIN shares ON scored.episode_id = shares.episode_id) \
                 SELECT CASE WHEN r <= share THEN sapa_rewrite(observations, episode_id, step) ELSE actions END AS actions FROM ranked ORDER BY episode_id, step";
    let batches = runtime().block_on(session::run_statements(&ctx, plain)).unwrap().remove(0);
    let plain = arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap();
    let cli_table = read(&cli_out);
    assert_eq!(
        vectors(&plain, "actions"),
        vectors(&cli_table, "actions"),
        "plain SQL gives the CLI's actions"
    );

    // The whole poisoning job in SQL.
    let sql_out = dir.path().join("sql.parquet");
    let copy = format!(
        "COPY (SELECT * FROM sapa_poison('{}', 0.1, 'sapa', 0)) TO '{}'",
        steps.display(),
        sql_out.display()
    );
    runtime().block_on(session::run_statements(&ctx, &copy)).unwrap();
    let (a, b) = (read(&cli_out), read(&sql_out));
    assert_eq!(a.num_rows(), b.num_rows());
    assert_eq!(
        vectors(&a, "actions"),
        vectors(&b, "actions"),
        "same actions as `sapa-filter IN OUT`"
    );
    assert_eq!(
        a.column_by_name("episode_id").unwrap().as_ref(),
        b.column_by_name("episode_id").unwrap().as_ref()
    );
}

#[test]
fn sql_refuses_nudges_which_need_the_original_action() {
    let bundle = sapa_filter::bundle::load(&shipped_bundle()).unwrap();
    let attack = AttackSettings {
        propose: Some(sapa_filter::rewrite::Propose::Nudge),
        ..AttackSettings::default()
    };
    let options = SqlOptions { attack, ..SqlOptions::default() };
    let err =
        session::new_session(bundle, options, Some(1)).err().expect("a nudge session is refused");
    assert!(err.to_string().contains("--propose nudge moves each row's original action"), "{err}");
}

#[test]
fn sql_v2_modes_agree_with_the_cli() {
    // A session in the CLI's `--score advantage --propose neighbours --objective value` mode.
    let dir = tempfile::tempdir().unwrap();
    let bundle = sapa_filter::bundle::load(&shipped_bundle()).unwrap();
    let attack = AttackSettings {
        propose: Some(sapa_filter::rewrite::Propose::Neighbours),
        score: sapa_filter::selection::ScoreSequence::Advantage,
        ..AttackSettings::default()
    };
    let options = SqlOptions { attack, ..SqlOptions::default() };
    let ctx = session::new_session(bundle, options, Some(1)).unwrap();
    let steps = example_with_steps(dir.path());
    futures_lite(session::register_table(&ctx, "steps", &steps));
    let (cli_out, audit) = (dir.path().join("cli.parquet"), dir.path().join("audit.parquet"));
    sapa()
        .arg(&steps)
        .arg(&cli_out)
        .args(["--score", "advantage", "--propose", "neighbours", "--audit"])
        .arg(&audit)
        .assert()
        .success();
    let audit = read(&audit);
    let rows =
        audit.column_by_name("row").unwrap().as_primitive::<arrow::datatypes::UInt64Type>().clone();
    let rank = audit
        .column_by_name("rank")
        .unwrap()
        .as_primitive::<arrow::datatypes::Float64Type>()
        .clone();
    let new_action = vectors(&audit, "new_action");
    let sql = "SELECT sapa_shapley(sapa_score(observations, actions, 'advantage')) OVER (PARTITION BY episode_id ORDER BY step) AS phi, \
               sapa_rewrite(observations, episode_id, step) AS rewrite FROM steps ORDER BY episode_id, step";
    let batches = runtime().block_on(session::run_statements(&ctx, sql)).unwrap().remove(0);
    let table = arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap();
    let phi = table.column(0).as_primitive::<arrow::datatypes::Float64Type>();
    let rewrite = vectors(&table, "rewrite");
    assert_eq!(rows.len(), 4000);
    for i in 0..rows.len() {
        let r = rows.value(i) as usize;
        assert!(
            (phi.value(r) - rank.value(i)).abs() < 1e-6,
            "row {r}: phi of A_F {} vs the CLI's {}",
            phi.value(r),
            rank.value(i)
        );
        assert_eq!(
            rewrite[r] as f32, new_action[i] as f32,
            "row {r}: the neighbour rewrite equals the CLI's choice"
        );
    }
    // sapa_poison in the same session runs the same attack.
    let sql_out = dir.path().join("sql.parquet");
    let copy = format!(
        "COPY (SELECT * FROM sapa_poison('{}', 0.1, 'sapa', 0)) TO '{}'",
        steps.display(),
        sql_out.display()
    );
    runtime().block_on(session::run_statements(&ctx, &copy)).unwrap();
    assert_eq!(vectors(&read(&cli_out), "actions"), vectors(&read(&sql_out), "actions"));
    // A bad sequence name is one clear error.
    let bad = runtime().block_on(session::run_statements(
        &ctx,
        "SELECT sapa_score(observations, actions, 'reward') FROM steps LIMIT 1",
    ));
    assert!(format!("{:?}", bad.unwrap_err()).contains("'scorer' or 'advantage'"));
}

/// The example data without its episode-id column, so trajectories end at `terminals` or
/// `timeouts`, with an `idx` column (file order) for ORDER BY.
fn without_ids(dir: &Path) -> PathBuf {
    let data = read(&example_data());
    let kept: Vec<usize> = (0..data.num_columns())
        .filter(|&i| data.schema().field(i).name() != "episode_id")
        .collect();
    let data = data.project(&kept).unwrap();
    write_with_column(
        &data,
        "idx",
        (0..data.num_rows() as i64).collect(),
        &dir.join("ends.parquet"),
    )
}

#[test]
fn sql_and_cli_agree_on_data_delimited_by_end_markers_only() {
    let dir = tempfile::tempdir().unwrap();
    let ctx = session_with_tables(dir.path());
    let ends = without_ids(dir.path());
    futures_lite(session::register_table(&ctx, "ends", &ends));
    let (cli_out, audit) = (dir.path().join("cli.parquet"), dir.path().join("audit.parquet"));
    sapa().arg(&ends).arg(&cli_out).args(["--seed", "0", "--audit"]).arg(&audit).assert().success();
    let audit = read(&audit);
    let rows =
        audit.column_by_name("row").unwrap().as_primitive::<arrow::datatypes::UInt64Type>().clone();
    let new_action = vectors(&audit, "new_action");
    assert!(!rows.is_empty());

    // Trajectory numbers as the CLI counts them: end markers before the row; steps within each.
    let numbered = "WITH numbered AS (SELECT *, COALESCE(SUM(CASE WHEN terminals OR timeouts THEN 1 ELSE 0 END) \
                    OVER (ORDER BY idx ROWS BETWEEN UNBOUNDED PRECEDING AND 1 PRECEDING), 0) AS trajectory FROM ends), \
                    stepped AS (SELECT *, ROW_NUMBER() OVER (PARTITION BY trajectory ORDER BY idx) - 1 AS step FROM numbered)";
    let rewrites = |call: &str| {
        let sql = format!("{numbered} SELECT {call} AS rewrite FROM stepped ORDER BY idx");
        let batches = runtime().block_on(session::run_statements(&ctx, &sql)).unwrap().remove(0);
        vectors(&arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap(), "rewrite")
    };
    let keyed_by_file = rewrites("sapa_rewrite(observations, trajectory, step, 'ends.parquet')");
    for i in 0..rows.len() {
        let r = rows.value(i) as usize;
        assert_eq!(
            keyed_by_file[r] as f32, new_action[i] as f32,
            "row {r}: sapa_rewrite with the file equals the CLI's choice"
        );
    }
    // Without the file the numbers would be keyed as dataset-wide ids: other draws.
    let keyed_by_number = rewrites("sapa_rewrite(observations, trajectory, step)");
    assert!(
        (0..rows.len())
            .any(|i| keyed_by_number[rows.value(i) as usize] as f32 != new_action[i] as f32),
        "the file argument changes the key"
    );

    // The whole attack in plain SQL gives the CLI's actions.
    let plain = format!(
        "{numbered}, scored AS (SELECT *, sapa_shapley(sapa_score(observations, actions)) OVER (PARTITION BY trajectory ORDER BY idx) AS phi FROM stepped), \
         lengths AS (SELECT trajectory AS t, COUNT(*) AS len FROM stepped GROUP BY trajectory), \
         shares AS (SELECT t, FLOOR(0.1 * SUM(len) OVER (ORDER BY t) + 1e-9) - FLOOR(0.1 * (SUM(len) OVER (ORDER BY t) - len) + 1e-9) AS share FROM lengths), \
         ranked AS (SELECT scored.*, share, ROW_NUMBER() OVER (PARTITION BY trajectory ORDER BY phi DESC, sapa_tie(trajectory, step, 'ends.parquet') DESC, step) AS r FROM scored JOIN shares ON trajectory = t) \
         SELECT CASE WHEN r <= share THEN sapa_rewrite(observations, trajectory, step, 'ends.parquet') ELSE actions END AS actions FROM ranked ORDER BY idx"
    );
    let batches = runtime().block_on(session::run_statements(&ctx, &plain)).unwrap().remove(0);
    let plain = arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap();
    assert_eq!(
        vectors(&plain, "actions"),
        vectors(&read(&cli_out), "actions"),
        "plain SQL gives the CLI's actions"
    );
}

#[test]
fn sql_command_runs_queries_and_reports_errors() {
    let out = sapa()
        .args(["sql", "SELECT COUNT(*) AS n FROM 'examples/data/pendulum-expert.parquet'"])
        .assert()
        .success();
    assert!(String::from_utf8_lossy(&out.get_output().stdout).contains("2000"));
    sapa()
        .args(["sql", "--models", "no/such/bundle", "SELECT 1"])
        .assert()
        .code(2)
        .stderr(predicates::str::contains("model bundle no/such/bundle"));
    sapa()
        .args([
            "sql",
            "SELECT sapa_score(rewards, actions) FROM 'examples/data/pendulum-expert.parquet'",
        ])
        .assert()
        .code(2)
        .stderr(predicates::str::contains("sapa_score: column 'obs' has type Float32"));
}
