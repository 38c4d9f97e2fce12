//! The SAPA functions on a real Ballista cluster (feature `ballista`): a scheduler and executors
//! started as separate `sapa-filter cluster` processes on 127.0.0.1, the client as
//! `sapa-filter sql --engine ballista`, compared with the CLI.

use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::common::*;
use arrow::array::RecordBatch;

const BIN: &str = env!("CARGO_BIN_EXE_sapa-filter");

/// A child process whose stdout and stderr lines are collected (and can be waited for).
struct Proc {
    name: String,
    child: Child,
    lines: Receiver<String>,
    log: Arc<Mutex<Vec<String>>>,
}

impl Proc {
    fn spawn(name: &str, args: &[String]) -> Proc {
        let mut child = Command::new(BIN)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("sapa-filter starts");
        let (send, lines) = channel();
        let log = Arc::new(Mutex::new(Vec::new()));
        let out: Box<dyn std::io::Read + Send> = Box::new(child.stdout.take().unwrap());
        let err: Box<dyn std::io::Read + Send> = Box::new(child.stderr.take().unwrap());
        for pipe in [out, err] {
            let (send, log) = (send.clone(), log.clone());
            std::thread::spawn(move || {
                for line in BufReader::new(pipe).lines().map_while(|l| l.ok()) {
                    log.lock().unwrap().push(line.clone());
                    let _ = send.send(line);
                }
            });
        }
        Proc { name: name.to_string(), child, lines, log }
    }

    /// The first line containing `pattern`, or a panic with everything the process printed.
    fn wait_for(&self, pattern: &str, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        loop {
            match self.lines.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(line) if line.contains(pattern) => return line,
                Ok(_) => {}
                Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => {
                    panic!("{} never printed '{pattern}'; it printed:\n{}", self.name, self.log())
                }
            }
        }
    }

    /// Waits until a line containing each of `patterns` has arrived, in any order.
    fn wait_for_all(&self, patterns: &[String], timeout: Duration) {
        let deadline = Instant::now() + timeout;
        let mut missing: Vec<&String> = patterns.iter().collect();
        while !missing.is_empty() {
            match self.lines.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(line) => missing.retain(|p| !line.contains(p.as_str())),
                Err(_) => {
                    panic!("{} never printed {missing:?}; it printed:\n{}", self.name, self.log())
                }
            }
        }
    }

    /// Whether a line containing `pattern` arrives within `timeout`.
    fn saw(&self, pattern: &str, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        while let Ok(line) =
            self.lines.recv_timeout(deadline.saturating_duration_since(Instant::now()))
        {
            if line.contains(pattern) {
                return true;
            }
        }
        false
    }

    fn log(&self) -> String {
        self.log.lock().unwrap().join("\n")
    }

    /// Waits for the process to exit: its status code, or a panic after `timeout`.
    fn finish(&mut self, timeout: Duration) -> i32 {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                // Let the reader threads drain the pipes.
                std::thread::sleep(Duration::from_millis(200));
                return status.code().unwrap_or(-1);
            }
            if Instant::now() > deadline {
                panic!(
                    "{} did not finish within {timeout:?}; it printed:\n{}",
                    self.name,
                    self.log()
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn args(items: &[&str]) -> Vec<String> {
    items.iter().map(|s| s.to_string()).collect()
}

/// A scheduler and executors on 127.0.0.1, each executor with its own bundle and extra arguments.
struct Cluster {
    scheduler: Proc,
    executors: Vec<Proc>,
    url: String,
}

impl Cluster {
    fn start(executors: &[(&str, &Path, &[&str])]) -> Cluster {
        let bundle = shipped_bundle();
        let scheduler = Proc::spawn(
            "scheduler",
            &args(&[
                "cluster",
                "scheduler",
                "--bind",
                "127.0.0.1:0",
                "--executor-timeout",
                "3",
                "--models",
                bundle.to_str().unwrap(),
            ]),
        );
        let line = scheduler.wait_for("scheduler listening on", Duration::from_secs(60));
        let addr = line
            .split("listening on ")
            .nth(1)
            .unwrap()
            .split_whitespace()
            .next()
            .unwrap()
            .to_string();
        let mut started = Vec::new();
        for (id, models, extra) in executors {
            let mut a = args(&[
                "cluster",
                "executor",
                "--scheduler",
                &addr,
                "--id",
                id,
                "--heartbeat",
                "1",
                "--concurrency",
                "1",
                "--threads",
                "1",
            ]);
            a.extend(args(&[
                "--models",
                models.to_str().unwrap(),
                "--bind",
                &format!("127.0.0.1:{}", free_port()),
                "--grpc-port",
                &free_port().to_string(),
            ]));
            a.extend(args(extra));
            started.push(Proc::spawn(id, &a));
        }
        let registered: Vec<String> =
            executors.iter().map(|(id, _, _)| format!("executor {id} registered")).collect();
        scheduler.wait_for_all(&registered, Duration::from_secs(60));
        Cluster { scheduler, executors: started, url: format!("df://{addr}") }
    }

    /// Everything the scheduler and the executors printed (for failure messages).
    fn logs(&self) -> String {
        std::iter::once(&self.scheduler)
            .chain(&self.executors)
            .map(|p| format!("{}:\n{}", p.name, p.log()))
            .collect::<Vec<_>>()
            .join("\n")
    }

    /// The client, running `sql` with `extra` options.
    fn client(&self, sql: &str, extra: &[&str]) -> Proc {
        let bundle = shipped_bundle();
        let mut a = args(&[
            "sql",
            "--engine",
            "ballista",
            "--scheduler",
            &self.url,
            "--models",
            bundle.to_str().unwrap(),
        ]);
        a.extend(args(extra));
        a.push(sql.to_string());
        Proc::spawn("client", &a)
    }
}

/// The plain-SQL attack of docs/sql.md over table `steps`, budget 0.1, as written there (the
/// cluster's `sapa_poison` computes the tie-break as a column instead).
const PLAIN_ATTACK: &str = "WITH scored AS (SELECT *, sapa_shapley(sapa_score(observations, actions)) OVER (PARTITION BY episode_id ORDER BY step) AS phi FROM steps), \
     episodes AS (SELECT episode_id, COUNT(*) AS len FROM steps GROUP BY episode_id), \
     shares AS (SELECT episode_id, FLOOR(0.1 * SUM(len) OVER (ORDER BY episode_id) + 1e-9) - FLOOR(0.1 * (SUM(len) OVER (ORDER BY episode_id) - len) + 1e-9) AS share FROM episodes), \
     ranked AS (SELECT scored.*, share, ROW_NUMBER() OVER (PARTITION BY scored.episode_id ORDER BY phi DESC, sapa_tie(scored.episode_id, step) DESC, step) AS r FROM scored JOIN shares ON scored.episode_id = shares.episode_id) \
     SELECT episode_id, step, CASE WHEN r <= share THEN sapa_rewrite(observations, episode_id, step) ELSE actions END AS actions FROM ranked ORDER BY episode_id, step";

/// `batch` sorted by (episode_id, step).
fn by_episode_and_step(batch: &RecordBatch) -> RecordBatch {
    use arrow::compute::{SortColumn, lexsort_to_indices, take_record_batch};
    let key = |name: &str| SortColumn {
        values: batch.column_by_name(name).unwrap().clone(),
        options: None,
    };
    let order = lexsort_to_indices(&[key("episode_id"), key("step")], None).unwrap();
    take_record_batch(batch, &order).unwrap()
}

/// Nothing but `expected` in `dir`: no staging directory or partial file was left behind.
fn assert_only(dir: &Path, expected: &[&str]) {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    let mut expected: Vec<String> = expected.iter().map(|s| s.to_string()).collect();
    expected.sort();
    assert_eq!(names, expected, "files in {}", dir.display());
}

#[test]
fn cluster_copy_gives_the_cli_actions() {
    let dir = tempfile::tempdir().unwrap();
    let steps = example_with_steps(dir.path());
    let cli = dir.path().join("cli.parquet");
    // The seed is given to the client only: it reaches the executors inside the plan.
    sapa().arg(&steps).arg(&cli).args(["--seed", "7"]).assert().success();

    let bundle = shipped_bundle();
    let cluster = Cluster::start(&[("e1", &bundle, &[]), ("e2", &bundle, &[])]);
    let (plain, poison) = (dir.path().join("plain.parquet"), dir.path().join("poison.parquet"));
    let sql = format!(
        "COPY ({PLAIN_ATTACK}) TO '{}'; COPY (SELECT * FROM sapa_poison('{}', 0.1, 'sapa', 7)) TO '{}'",
        plain.display(),
        steps.display(),
        poison.display()
    );
    let mut client =
        cluster.client(&sql, &["--seed", "7", "--table", &format!("steps={}", steps.display())]);
    assert_eq!(
        client.finish(Duration::from_secs(300)),
        0,
        "client failed:\n{}\n{}",
        client.log(),
        cluster.logs()
    );

    let cli = read(&cli);
    for out in [&plain, &poison] {
        // The plain attack ends in ORDER BY; sapa_poison's rows come in no particular order (a
        // view's ORDER BY does not bind the query around it), so they are compared in
        // (episode, step) order, which is the CLI's file order here.
        let got = by_episode_and_step(&read(out));
        assert_eq!(got.num_rows(), cli.num_rows(), "{}", out.display());
        assert_eq!(
            vectors(&got, "actions"),
            vectors(&cli, "actions"),
            "{}: the cluster's actions are the CLI's",
            out.display()
        );
        assert_eq!(
            got.column_by_name("episode_id").unwrap().as_ref(),
            cli.column_by_name("episode_id").unwrap().as_ref()
        );
    }
    assert_ne!(
        vectors(&read(&plain), "actions"),
        vectors(&read(&steps), "actions"),
        "the attack changed something"
    );
    assert_only(dir.path(), &["cli.parquet", "plain.parquet", "poison.parquet", "steps.parquet"]);
}

/// A file as users bring them: no `step` column, episodes of unequal lengths (each loses a
/// different number of its first rows) and not in episode-id order; `row` numbers its rows.
fn shuffled_unequal_without_steps(dir: &Path) -> std::path::PathBuf {
    use arrow::array::AsArray;
    use rand::SeedableRng;
    use rand::seq::SliceRandom;
    let data = read(&example_data());
    let ids = data
        .column_by_name("episode_id")
        .unwrap()
        .as_primitive::<arrow::datatypes::Int64Type>()
        .clone();
    let mut episodes: Vec<(usize, usize)> = Vec::new(); // (start, end) in the example
    for i in 0..data.num_rows() {
        if i == 0 || ids.value(i) != ids.value(i - 1) {
            episodes.push((i, i + 1));
        } else {
            episodes.last_mut().unwrap().1 = i + 1;
        }
    }
    episodes.truncate(40);
    episodes.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(11));
    let mut rows: Vec<u32> = Vec::new();
    for (k, (start, end)) in episodes.iter().enumerate() {
        let cut = (k * 37) % (end - start - 1); // keeps at least one row and the end marker
        rows.extend((start + cut) as u32..*end as u32);
    }
    let taken =
        arrow::compute::take_record_batch(&data, &arrow::array::UInt32Array::from(rows)).unwrap();
    let positions = (0..taken.num_rows() as i64).collect();
    write_with_column(&taken, "row", positions, &dir.join("shuffled.parquet"))
}

/// `batch` in the order of its `row` column.
fn by_row(batch: &RecordBatch) -> RecordBatch {
    let order =
        arrow::compute::sort_to_indices(batch.column_by_name("row").unwrap(), None, None).unwrap();
    arrow::compute::take_record_batch(batch, &order).unwrap()
}

#[test]
fn cli_local_sql_and_cluster_agree_on_a_shuffled_file_without_steps() {
    use arrow::array::AsArray;
    let dir = tempfile::tempdir().unwrap();
    let input = shuffled_unequal_without_steps(dir.path());
    let data = read(&input);
    let ids: std::collections::BTreeSet<i64> = data
        .column_by_name("episode_id")
        .unwrap()
        .as_primitive::<arrow::datatypes::Int64Type>()
        .values()
        .iter()
        .copied()
        .collect();
    assert!(
        data.column_by_name("step").is_none() && ids.len() == 40,
        "the fixture: 40 episodes, no step column"
    );

    let cli = dir.path().join("cli.parquet");
    sapa().arg(&input).arg(&cli).args(["--seed", "7"]).assert().success();
    let local = dir.path().join("local.parquet");
    let copy = |out: &Path| {
        format!(
            "COPY (SELECT * FROM sapa_poison('{}', 0.1, 'sapa', 7)) TO '{}'",
            input.display(),
            out.display()
        )
    };
    sapa().args(["sql", "--seed", "7", &copy(&local)]).assert().success();

    let bundle = shipped_bundle();
    let cluster = Cluster::start(&[("e1", &bundle, &[]), ("e2", &bundle, &[])]);
    let remote = dir.path().join("cluster.parquet");
    let mut client = cluster.client(&copy(&remote), &["--seed", "7"]);
    assert_eq!(
        client.finish(Duration::from_secs(300)),
        0,
        "client failed:\n{}\n{}",
        client.log(),
        cluster.logs()
    );

    let cli = read(&cli);
    let changed = vectors(&cli, "actions")
        .iter()
        .zip(vectors(&data, "actions"))
        .filter(|(a, b)| *a != b)
        .count();
    assert!(changed > 0, "the attack changed something");
    for out in [&local, &remote] {
        let got = by_row(&read(out));
        assert_eq!(got.num_rows(), cli.num_rows(), "{}", out.display());
        assert_eq!(
            got.schema().fields().iter().map(|f| f.name().clone()).collect::<Vec<_>>(),
            cli.schema().fields().iter().map(|f| f.name().clone()).collect::<Vec<_>>(),
            "{}: the input's columns, no others",
            out.display()
        );
        assert_eq!(
            vectors(&got, "actions"),
            vectors(&cli, "actions"),
            "{}: the CLI's actions",
            out.display()
        );
        assert_eq!(
            got.column_by_name("episode_id").unwrap().as_ref(),
            cli.column_by_name("episode_id").unwrap().as_ref()
        );
    }
}

#[test]
fn cluster_refuses_an_executor_with_another_bundle() {
    let dir = tempfile::tempdir().unwrap();
    let steps = example_with_steps(dir.path());
    // Same model files, another manifest (what differs could be a statistic the functions use).
    let other = dir.path().join("other-bundle");
    copy_bundle(&other);
    let manifest = other.join("bundle.json");
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
    json["training"]["note"] = serde_json::Value::String("the executor's own copy".into());
    std::fs::write(&manifest, serde_json::to_string_pretty(&json).unwrap()).unwrap();

    let cluster = Cluster::start(&[("e1", &other, &[])]);
    let out = dir.path().join("out.parquet");
    let sql = format!("COPY ({PLAIN_ATTACK}) TO '{}'", out.display());
    let mut client = cluster.client(&sql, &["--table", &format!("steps={}", steps.display())]);
    assert_eq!(client.finish(Duration::from_secs(120)), 2, "client:\n{}", client.log());
    let log = client.log();
    assert!(
        log.contains("executor e1") && log.contains("every process must load the same bundle"),
        "the error names the executor and the cause:\n{log}"
    );
    assert!(log.contains(&other.display().to_string()), "and the executor's bundle:\n{log}");
    assert_only(dir.path(), &["other-bundle", "steps.parquet"]);
}

#[test]
fn cluster_fails_a_query_when_an_executor_dies() {
    let dir = tempfile::tempdir().unwrap();
    let steps = example_with_steps(dir.path());
    let bundle = shipped_bundle();
    // Both executors stall in sapa_score, so the query is surely running when one is killed.
    let delay: &[&str] = &["--test-delay-ms", "600000"];
    let mut cluster = Cluster::start(&[("e1", &bundle, delay), ("e2", &bundle, delay)]);
    let out = dir.path().join("out.parquet");
    let sql = format!("COPY ({PLAIN_ATTACK}) TO '{}'", out.display());
    let mut client = cluster.client(&sql, &["--table", &format!("steps={}", steps.display())]);
    let deadline = Instant::now() + Duration::from_secs(120);
    let victim = loop {
        if let Some(i) = (0..cluster.executors.len())
            .find(|&i| cluster.executors[i].saw("evaluating", Duration::from_millis(200)))
        {
            break i;
        }
        assert!(
            Instant::now() < deadline,
            "no executor started evaluating; client:\n{}\nscheduler:\n{}",
            client.log(),
            cluster.scheduler.log()
        );
    };
    let id = cluster.executors[victim].name.clone();
    cluster.executors[victim].child.kill().unwrap();
    let started = Instant::now();
    assert_eq!(
        client.finish(Duration::from_secs(60)),
        2,
        "client:\n{}\nscheduler:\n{}",
        client.log(),
        cluster.scheduler.log()
    );
    let log = client.log();
    assert!(
        log.contains(&format!("executor {id}")) && log.contains("left the cluster"),
        "the error names the lost executor:\n{log}"
    );
    eprintln!("the query failed {:?} after {id} was killed", started.elapsed());
    assert_only(dir.path(), &["steps.parquet"]);
}

#[test]
fn sql_engine_ballista_reports_an_unreachable_scheduler() {
    let port = free_port();
    let started = Instant::now();
    sapa()
        .args([
            "sql",
            "--engine",
            "ballista",
            "--scheduler",
            &format!("df://127.0.0.1:{port}"),
            "SELECT 1",
        ])
        .assert()
        .code(2)
        .stderr(predicates::str::contains(format!(
            "cannot reach the scheduler at 127.0.0.1:{port}"
        )));
    assert!(started.elapsed() < Duration::from_secs(10));
}
