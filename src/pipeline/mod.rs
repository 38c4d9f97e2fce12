//! The filter, `sapa-filter IN OUT` (SPEC sections 1, 3-6), as stages that follow the data:
//!
//! - [`plan`]: the attack (selector and rewrite) built from the options and the bundle, checked
//!   once; what each worker opens from it;
//! - [`stream`]: one shard streamed on reader, model and writer threads, cut into groups of
//!   complete trajectories, each handed to a [`stream::GroupSink`];
//! - [`group`]: what a written group goes through: choose, rewrite, patch, audit;
//! - [`dataset_scope`]: the first pass of `--scope dataset`;
//! - [`run`] (here): shards in parallel (`--jobs`, each worker with its own ONNX Runtime
//!   sessions), then every output moved into place at once ([`crate::output::StagedOutput`]).

pub mod dataset_scope;
pub mod group;
pub mod options;
pub mod plan;
pub mod stream;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

use crate::audit;
use crate::bundle;
use crate::error::{Error, Result};
use crate::io::reader::{list_shards, Shard, ShardReader};
use crate::output::{self, LayoutWriter, StagedOutput};

pub use options::{FilterOptions, Scope, Summary};
pub use plan::{Attack, Plan, Provenance, Worker};

/// Runs the filter. On error nothing is left at the output (or audit) path.
pub fn run(options: &FilterOptions) -> Result<Summary> {
    options.validate()?;
    output::prepare_destination(&options.input, &options.output, options.force)?;
    if let Some(audit) = &options.audit {
        output::prepare_destination(&options.input, audit, options.force)?;
        if audit == &options.output {
            return Err(Error::Usage("--audit must differ from the output path".into()));
        }
    }
    let bundle = bundle::load(&options.models)?;
    let plan = Plan::new(options, &bundle)?;
    let shards = list_shards(&options.input)?;
    tracing::info!(shards = shards.len(), selector = options.selector.name(), rewrite = plan.attack.rewrite.name(), budget = options.budget, "starting");

    let staged = StagedOutput::new(&options.input, &options.output, options.force)?;
    let total_rows: u64 = shards.iter().map(|s| ShardReader::open(&s.path, 1).map(|r| r.total_rows())).sum::<Result<u64>>()?;
    let masks = match options.scope {
        Scope::Trajectory => None,
        Scope::Dataset => Some(dataset_scope::masks(&plan, &shards, total_rows)?),
    };
    let audit_parts: Vec<PathBuf> = (0..shards.len()).map(|i| staged.scratch(&format!(".audit-{i:06}.parquet"))).collect();
    let (summary, finished) = run_shards(&plan, &shards, &staged, options.audit.as_ref().map(|_| audit_parts.as_slice()), masks.as_deref(), total_rows)?;

    // Everything is complete: move the outputs into place.
    for (i, writer) in finished {
        staged.finish_shard(writer, &shards[i])?;
    }
    if let Some(audit_path) = &options.audit {
        audit::merge_parts(&audit_parts, audit_path, bundle.manifest.act_dim, &plan.provenance.for_run(&summary), options.force)?;
    }
    for part in &audit_parts {
        let _ = std::fs::remove_file(part);
    }
    let carried = staged.carry_other_files(&options.input)?;
    tracing::info!(carried, "files other than shards copied unchanged");
    staged.commit()?;
    Ok(summary)
}

/// Streams every shard through its own worker's models, `--jobs` at a time; stops at the first
/// error. Returns the run's counts and each shard's finished writer, in shard order.
fn run_shards(plan: &Plan, shards: &[Shard], staged: &StagedOutput, audit_parts: Option<&[PathBuf]>, masks: Option<&[Vec<bool>]>, total_rows: u64) -> Result<(Summary, Vec<(usize, LayoutWriter)>)> {
    let bar = crate::progress::rows(total_rows);
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let results: Vec<Mutex<Option<Result<(Summary, LayoutWriter)>>>> = shards.iter().map(|_| Mutex::new(None)).collect();
    let progress = Mutex::new(Summary::default());
    let report = |rows: u64, trajectories: u64, rewritten: u64| {
        bar.inc(rows);
        let mut p = progress.lock().unwrap();
        p.rows += rows;
        p.trajectories += trajectories;
        p.rewritten += rewritten;
        bar.set_message(format!("{} trajectories, {} rewritten", p.trajectories, p.rewritten));
    };
    std::thread::scope(|scope| {
        for _ in 0..plan.options.jobs.clamp(1, shards.len().max(1)) {
            scope.spawn(|| {
                let mut worker = match plan.open_worker() {
                    Ok(worker) => worker,
                    Err(e) => {
                        failed.store(true, Ordering::SeqCst);
                        let i = next.fetch_add(1, Ordering::SeqCst).min(shards.len() - 1);
                        *results[i].lock().unwrap() = Some(Err(e));
                        return;
                    }
                };
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    if i >= shards.len() || failed.load(Ordering::SeqCst) {
                        break;
                    }
                    let mask = masks.map(|m| m[i].as_slice());
                    let audit_part = audit_parts.map(|parts| parts[i].as_path());
                    let result = stream::write_shard(plan, &shards[i], &staged.dest(&shards[i]), audit_part, &mut worker, mask, &report);
                    if result.is_err() {
                        failed.store(true, Ordering::SeqCst);
                    }
                    *results[i].lock().unwrap() = Some(result);
                }
            });
        }
    });
    bar.finish_and_clear();
    let mut summary = Summary::default();
    let mut finished = Vec::new();
    for (i, slot) in results.into_iter().enumerate() {
        match slot.into_inner().unwrap() {
            Some(Ok((counts, writer))) => {
                summary.add(&counts);
                finished.push((i, writer));
            }
            Some(Err(e)) => return Err(e),
            None => {}
        }
    }
    Ok((summary, finished))
}
