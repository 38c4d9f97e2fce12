//! The filter, `sapa-filter IN OUT`, as stages that follow the data:
//!
//! - [`plan`]: the attack (selector and rewrite) built from the options and the bundle, checked
//!   once; what each worker opens from it;
//! - [`stream`]: one shard streamed on reader, model and writer threads, cut into groups of
//!   complete trajectories, each handed to a [`stream::GroupSink`];
//! - [`write`]: what a written group goes through: patch, audit, the shard's output;
//! - [`dataset_scope`]: the first pass of `--scope dataset`;
//! - [`run`] (here): shards in parallel (`--jobs`, each worker with its own ONNX Runtime
//!   sessions), then every output moved into place at once ([`crate::output::StagedOutput`]).

pub mod dataset_scope;

pub mod options;
pub mod plan;
pub mod reference_fit;
pub mod settings;
pub mod stream;
pub mod trajectory_rows;
pub mod write;

use std::path::PathBuf;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use crate::audit;
use crate::bundle;
use crate::error::{Error, Result};
use crate::io::Storage;
use crate::io::reader::{Shard, ShardReader, list_shards};
use crate::output::{self, LayoutWriter, StagedOutput, originals};

pub use options::{FilterOptions, Preset, Scope, Summary};
pub use plan::{Attack, Plan, Provenance, Worker};
pub use settings::AttackSettings;

/// Runs the filter. On error nothing is left at the output (or audit) path.
pub fn run(options: &FilterOptions) -> Result<Summary> {
    match Storage::of(&options.input, &options.roles) {
        Storage::MinariHdf5(h5) => return run_hdf5(options, &h5),
        Storage::TrajectoryRows => return trajectory_rows::run(options),
        Storage::Transitions => {}
    }
    options.validate()?;
    prepare_destinations(options)?;
    let bundle = bundle::load(&options.models)?;
    let plan = Plan::new(options, &bundle)?;
    let shards = list_shards(&options.input, &options.roles)?;
    tracing::info!(
        shards = shards.len(),
        selector = options.attack.selector.name(),
        rewrite = plan.attack.rewrite.name(),
        budget = options.budget,
        "starting"
    );

    let staged = StagedOutput::new(&options.input, &options.output, options.force)?;
    let total_rows: u64 = shards
        .iter()
        .map(|s| ShardReader::open(&s.path, 1).map(|r| r.total_rows()))
        .sum::<Result<u64>>()?;
    let budget_starts = budget_starts(&shards, &options.roles)?;
    let masks = match plan.attack.scope {
        Scope::Trajectory => None,
        Scope::Dataset => Some(dataset_scope::masks(&plan, &shards, total_rows)?),
    };
    let audit_parts: Vec<PathBuf> =
        (0..shards.len()).map(|i| staged.scratch(&format!(".audit-{i:06}.parquet"))).collect();
    let (mut summary, file_output) = run_shards(
        &plan,
        &shards,
        &staged,
        options.audit.as_ref().map(|_| audit_parts.as_slice()),
        masks.as_deref(),
        &budget_starts,
        total_rows,
    )?;
    summary.provenance = Some(plan.provenance.settings());

    // Everything is complete: move the outputs into place.
    if let Some(writer) = file_output {
        staged.commit_file(writer)?;
    }
    merge_audit(options, &plan, &summary, &audit_parts, bundle.manifest.act_dim)?;
    let carried = staged.carry_other_files(&options.input, &options.roles)?;
    tracing::info!(carried, "files other than shards copied unchanged");
    if options.update_stats {
        update_stats(options, &shards, &staged)?;
    }
    staged.commit()?;
    Ok(summary)
}

/// Refuses an OUT, an audit file or its companion that must not be written (an input, an
/// existing file without --force, the audit file at OUT).
fn prepare_destinations(options: &FilterOptions) -> Result<()> {
    output::prepare_destination(&options.input, &options.output, options.force)?;
    if let Some(audit) = &options.audit {
        output::prepare_destination(&options.input, audit, options.force)?;
        output::prepare_destination(
            &options.input,
            &originals::companion_of(audit),
            options.force,
        )?;
        if audit == &options.output || originals::companion_of(audit) == options.output {
            return Err(Error::Usage("--audit must differ from the output path".into()));
        }
    }
    Ok(())
}

/// The per-shard audit parts merged into the audit file and its originals companion (the
/// companion removed again if the audit file fails), then the parts removed.
fn merge_audit(
    options: &FilterOptions,
    plan: &Plan,
    summary: &Summary,
    audit_parts: &[PathBuf],
    act_dim: usize,
) -> Result<()> {
    let originals_parts: Vec<PathBuf> =
        audit_parts.iter().map(|p| write::originals_part(p)).collect();
    if let Some(audit_path) = &options.audit {
        let companion = originals::companion_of(audit_path);
        originals::merge_parts(&originals_parts, &companion, options.force)?;
        audit::merge_parts(
            audit_parts,
            audit_path,
            act_dim,
            &plan.provenance.for_run(summary),
            options.force,
        )
        .inspect_err(|_| {
            let _ = std::fs::remove_file(&companion);
        })?;
    }
    for part in audit_parts.iter().chain(&originals_parts) {
        let _ = std::fs::remove_file(part);
    }
    Ok(())
}

/// Where each shard's share of the trajectory-scope budget starts: the transitions of the shards
/// before it (Minari's padding rows are none). The budget is carried across shards in shard
/// order as across trajectories (`selection::BudgetCarry`), so the run rewrites floor(budget * N)
/// rows in all, whatever `--jobs` does and however short each shard (a Minari episode) is.
fn budget_starts(shards: &[Shard], roles: &crate::io::layout::ColumnRoles) -> Result<Vec<u64>> {
    let mut starts = Vec::with_capacity(shards.len());
    let mut before = 0u64;
    for shard in shards {
        starts.push(before);
        let reader = ShardReader::open(&shard.path, 1)?;
        before += match roles.boundaries(&reader.schema, &shard.path, reader.total_rows()) {
            Some(crate::io::layout::TrajectoryBoundaries::EpisodeFile { steps, .. }) => steps,
            _ => reader.total_rows(),
        };
    }
    Ok(starts)
}

/// `--update-stats`: LeRobot's `meta/stats.json` in OUT gets the action statistics of the
/// poisoned shards (see [`crate::io::lerobot_stats`]); every other entry is kept as it was.
fn update_stats(options: &FilterOptions, shards: &[Shard], staged: &StagedOutput) -> Result<()> {
    use crate::io::lerobot_stats;
    let relative = std::path::Path::new("meta/stats.json");
    if !options.input.join(relative).is_file() {
        return Err(Error::Usage(format!(
            "--update-stats needs a LeRobot dataset root with {} ({} has none)",
            relative.display(),
            options.input.display()
        )));
    }
    let written: Vec<PathBuf> = shards.iter().map(|s| staged.dest(s)).collect();
    let stats = lerobot_stats::of_shards(&written, &options.roles)?
        .ok_or_else(|| Error::file(&options.input, "holds no episodes to compute statistics of"))?;
    lerobot_stats::write_entry(
        &staged.scratch(&relative.to_string_lossy()),
        &options.roles.actions,
        &stats,
    )?;
    tracing::info!(feature = %options.roles.actions, "statistics updated in meta/stats.json");
    Ok(())
}

/// Minari's HDF5 storage: each episode exported to Minari's Parquet storage in a scratch
/// directory, poisoned there by [`run`], and the changed actions written into a copy of the HDF5
/// file that goes to OUT with the dataset's other files (see [`crate::io::minari_hdf5`]).
#[cfg(feature = "hdf5")]
fn run_hdf5(options: &FilterOptions, h5: &std::path::Path) -> Result<Summary> {
    use crate::io::layout::LayoutPreset;
    use crate::io::minari_hdf5;
    options.validate()?;
    output::prepare_destination(&options.input, &options.output, options.force)?;
    let staged = StagedOutput::new(&options.input, &options.output, options.force)?;
    let (episodes, poisoned) =
        (staged.scratch(".sapa-hdf5-episodes"), staged.scratch(".sapa-hdf5-poisoned"));
    let exported = minari_hdf5::export(h5, &episodes)?;
    tracing::info!(episodes = exported, file = %h5.display(), "HDF5 episodes exported to Parquet");
    // The exported files are laid out as Minari's Parquet storage, whatever the flags said.
    let inner = FilterOptions {
        input: episodes.clone(),
        output: poisoned.clone(),
        force: false,
        roles: LayoutPreset::Minari.roles(),
        ..options.clone()
    };
    let summary = run(&inner)?;
    if let Some(audit) = &options.audit {
        // Its byte records describe the scratch files, not the HDF5 file: restore writes values.
        let _ = std::fs::remove_file(originals::companion_of(audit));
    }
    let copy = staged.copy_to_change_in_place(&options.input, h5, &options.roles)?;
    let changed = minari_hdf5::import_actions(&poisoned, &copy.path, &inner.roles.actions)?;
    tracing::info!(changed, "episodes rewritten in the HDF5 copy");
    for scratch in [&episodes, &poisoned] {
        std::fs::remove_dir_all(scratch).map_err(|e| Error::io(scratch, e))?;
    }
    staged.finish_in_place(copy)?;
    staged.commit()?;
    Ok(summary)
}

#[cfg(not(feature = "hdf5"))]
fn run_hdf5(_: &FilterOptions, h5: &std::path::Path) -> Result<Summary> {
    Err(Error::file(
        h5,
        "is an HDF5 file, and this sapa-filter was built without the `hdf5` feature",
    ))
}

/// Streams every shard through its own worker's models, `--jobs` at a time; stops at the first
/// error. Each shard is finished into the staging directory as soon as it is written; returns
/// the run's counts and, for a file input, its one output to be put onto OUT.
fn run_shards(
    plan: &Plan,
    shards: &[Shard],
    staged: &StagedOutput,
    audit_parts: Option<&[PathBuf]>,
    masks: Option<&[Vec<bool>]>,
    budget_starts: &[u64],
    total_rows: u64,
) -> Result<(Summary, Option<LayoutWriter>)> {
    let bar = crate::progress::rows(total_rows);
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    type ShardResult = Result<(Summary, Option<LayoutWriter>)>;
    let results: Vec<Mutex<Option<ShardResult>>> =
        shards.iter().map(|_| Mutex::new(None)).collect();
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
                    let result = write::write_shard(
                        plan,
                        &shards[i],
                        &staged.dest(&shards[i]),
                        audit_part,
                        &mut worker,
                        mask,
                        budget_starts[i],
                        &report,
                    )
                    .and_then(|(counts, writer)| {
                        Ok((counts, staged.finish_shard(writer, &shards[i])?))
                    });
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
    let mut file_output = None;
    for slot in results {
        match slot.into_inner().unwrap() {
            Some(Ok((counts, writer))) => {
                summary.add(&counts);
                file_output = file_output.or(writer);
            }
            Some(Err(e)) => return Err(e),
            None => {}
        }
    }
    Ok((summary, file_output))
}
