//! The streaming filter, `sapa-filter IN OUT` (SPEC sections 1, 3-6).
//!
//! Per shard: read record batches, score them in bulk, cut the stream into complete
//! trajectories (carrying a trajectory that crosses a batch boundary into the next round),
//! rank and select key actions, rewrite them in batches, patch only the action column and write
//! the batches out in the input's layout. Memory is bounded by the batch size plus the longest
//! trajectory. Shards run in parallel (`--jobs`), each worker with its own ONNX Runtime sessions.
//!
//! Within a shard three threads form a pipeline: a reader decodes the next record batches, the
//! worker runs the models on this one, and a writer encodes and compresses the finished ones, so
//! Parquet's work overlaps with inference. The channels between them hold a few batches, so
//! memory stays bounded; the order of rows, and so the output, is the same as one thread's.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender};
use std::sync::Mutex;

use arrow::array::RecordBatch;
use clap::ValueEnum;
use serde::Serialize;
use serde_json::json;

use crate::audit::{self, AuditPart, AuditRecord};
use crate::bundle::{self, LoadedBundle};
use crate::error::{Error, Result};
use crate::io::columns::{self, BatchPlace, TrajectoryKey};
use crate::io::layout::{ColumnRoles, TrajectoryBoundaries};
use crate::io::reader::{column_of, list_shards, Segmenter, Segments, Shard, ShardReader};
use crate::output::{self, LayoutWriter};
use crate::randomness::{Purpose, TrajectoryRng};
use crate::rewrite::{Corruption, RewriteMode, Rewriter, Target};
use crate::scoring::{Models, RuntimeOptions};
use crate::selection::{self, AdvantageSelector, BernoulliSelector, RandomSelector, SapaSelector, Selector, SelectorKind, TrajectoryView, TssSelector};
use crate::shapley::ShapleyWeights;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Scope {
    /// ceil(budget * len) steps in every trajectory (one pass).
    #[default]
    Trajectory,
    /// The global top fraction of all steps (two passes).
    Dataset,
}

#[derive(Clone, Debug)]
pub struct FilterOptions {
    pub input: PathBuf,
    pub output: PathBuf,
    pub models: PathBuf,
    pub selector: SelectorKind,
    pub budget: f64,
    pub scope: Scope,
    pub half_width: usize,
    pub candidates: usize,
    pub rewrite: RewriteMode,
    /// RIQL's corruption range r (in standard deviations of each action dimension).
    pub corruption_range: f32,
    pub value_quantile: f64,
    pub seed: u64,
    pub roles: ColumnRoles,
    pub audit: Option<PathBuf>,
    pub jobs: usize,
    pub threads: usize,
    pub batch_size: usize,
    pub force: bool,
}

/// Counts of one run (or one shard).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Summary {
    pub rows: u64,
    pub trajectories: u64,
    pub rewritten: u64,
    pub score_before_sum: f64,
    pub score_after_sum: f64,
    pub shards: u64,
}

impl Summary {
    fn add(&mut self, other: &Summary) {
        self.rows += other.rows;
        self.trajectories += other.trajectories;
        self.rewritten += other.rewritten;
        self.score_before_sum += other.score_before_sum;
        self.score_after_sum += other.score_after_sum;
        self.shards += other.shards;
    }

    pub fn mean_score_before(&self) -> f64 {
        self.score_before_sum / self.rewritten.max(1) as f64
    }

    pub fn mean_score_after(&self) -> f64 {
        self.score_after_sum / self.rewritten.max(1) as f64
    }
}

/// Everything a worker needs that does not change between shards.
struct Plan<'a> {
    options: &'a FilterOptions,
    bundle: &'a LoadedBundle,
    weights: ShapleyWeights,
    rewriter: Rewriter,
    provenance: serde_json::Value,
}

impl Plan<'_> {
    /// A fresh selector for one worker (critic-based ones open their own session).
    fn selector(&self) -> Result<Box<dyn Selector>> {
        let mean = self.bundle.manifest.score_process.mean;
        let critic = |file| Models::open_critic(self.bundle, file, self.runtime());
        Ok(match self.options.selector {
            SelectorKind::Sapa => Box::new(SapaSelector { mean, weights: self.weights.clone() }),
            SelectorKind::Tss => Box::new(TssSelector { mean }),
            SelectorKind::Random => Box::new(RandomSelector),
            SelectorKind::Advantage => Box::new(AdvantageSelector { critic: critic(bundle::CRITIC_REWARD_FILE)? }),
            SelectorKind::RfAdvantage => Box::new(AdvantageSelector { critic: critic(bundle::CRITIC_SCORER_FILE)? }),
            SelectorKind::RiqlRandom | SelectorKind::RiqlAdversarial => Box::new(BernoulliSelector),
        })
    }

    /// The model sessions of one worker.
    fn models(&self) -> Result<Models> {
        let mut models = Models::open(self.bundle, self.runtime())?;
        if self.options.selector == SelectorKind::RiqlAdversarial {
            models.critic = Some(Models::open_critic(self.bundle, bundle::CRITIC_REWARD_FILE, self.runtime())?);
        }
        Ok(models)
    }

    fn runtime(&self) -> RuntimeOptions {
        RuntimeOptions { threads: self.options.threads }
    }
}

fn validate(options: &FilterOptions) -> Result<()> {
    if !(0.0..=1.0).contains(&options.budget) {
        return Err(Error::Usage(format!("--budget must be in [0, 1], got {}", options.budget)));
    }
    if !(0.0 < options.value_quantile && options.value_quantile < 1.0) {
        return Err(Error::Usage(format!("--value-quantile must be in (0, 1), got {}", options.value_quantile)));
    }
    if options.candidates == 0 {
        return Err(Error::Usage("--candidates must be at least 1".into()));
    }
    Ok(())
}

/// Runs the filter. On error nothing is left at the output (or audit) path.
pub fn run(options: &FilterOptions) -> Result<Summary> {
    validate(options)?;
    output::check_destination(&options.input, &options.output, options.force)?;
    if let Some(audit) = &options.audit {
        output::check_destination(&options.input, audit, options.force)?;
        if audit == &options.output {
            return Err(Error::Usage("--audit must differ from the output path".into()));
        }
    }
    let bundle = bundle::load(&options.models)?;
    let manifest = &bundle.manifest;
    if let Some(file) = options.selector.critic_file() {
        if !bundle.has(file) {
            Models::open_critic(&bundle, file, RuntimeOptions::default())?;
        }
    }
    if options.selector.is_riql() && options.scope == Scope::Dataset {
        return Err(Error::Usage(format!("--selector {} picks each transition independently; --scope dataset does not apply", options.selector.name())));
    }
    if options.selector.is_riql() && manifest.action_std.len() != manifest.act_dim {
        return Err(Error::bundle(&options.models, "has no action_std (written by fit since 0.1); refit the bundle for the riql attacks"));
    }
    let weights = ShapleyWeights::new(&manifest.score_process.process(), options.half_width).map_err(Error::Usage)?;
    let corruption = options.selector.is_riql().then(|| Corruption {
        range: options.corruption_range,
        std: manifest.action_std.clone(),
        adversarial: options.selector == SelectorKind::RiqlAdversarial,
    });
    let rewriter = Rewriter {
        mode: options.rewrite,
        corruption,
        candidates: options.candidates,
        low_value: manifest.phi.standardised_quantile(options.value_quantile),
        low: manifest.action_low.clone(),
        high: manifest.action_high.clone(),
    };
    let shards = list_shards(&options.input)?;
    let provenance = json!({
        "tool": "sapa-filter",
        "version": env!("CARGO_PKG_VERSION"),
        "selector": options.selector,
        "budget": options.budget,
        "scope": options.scope,
        "window_half_width": options.half_width,
        "rewrite": if options.selector.is_riql() { json!(options.selector.name()) } else { json!(options.rewrite) },
        "corruption_range": if options.selector.is_riql() { json!(options.corruption_range) } else { json!(null) },
        "candidates": options.candidates,
        "value_quantile": options.value_quantile,
        "seed": options.seed,
        "bundle_digest": manifest.digest,
    });
    let plan = Plan { options, bundle: &bundle, weights, rewriter, provenance };
    tracing::info!(shards = shards.len(), selector = options.selector.name(), budget = options.budget, "starting");

    let single_file = options.input.is_file();
    let staging = audit::staging_dir(&options.output)?;
    let total_rows: u64 = shards.iter().map(|s| ShardReader::open(&s.path, 1).map(|r| r.total_rows())).sum::<Result<u64>>()?;

    let masks = match options.scope {
        Scope::Trajectory => None,
        Scope::Dataset => Some(dataset_scope_masks(&plan, &shards, total_rows)?),
    };

    let bar = crate::progress::rows(total_rows);
    let dests: Vec<PathBuf> = shards
        .iter()
        .map(|s| if single_file { options.output.clone() } else { staging.path().join(&s.relative) })
        .collect();
    let parts: Vec<PathBuf> = (0..shards.len()).map(|i| staging.path().join(format!(".audit-{i:06}.parquet"))).collect();
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let results: Vec<Mutex<Option<Result<(Summary, Option<LayoutWriter>)>>>> = shards.iter().map(|_| Mutex::new(None)).collect();
    let progress = Mutex::new(Summary::default());
    std::thread::scope(|scope| {
        for _ in 0..options.jobs.clamp(1, shards.len().max(1)) {
            scope.spawn(|| {
                let opened = plan.models().and_then(|m| Ok((m, plan.selector()?)));
                let (mut models, mut selector) = match opened {
                    Ok(pair) => pair,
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
                    let mask = masks.as_ref().map(|m| m[i].as_slice());
                    let audit_part = options.audit.as_ref().map(|_| parts[i].as_path());
                    let result = process_shard(&plan, &shards[i], &dests[i], audit_part, &mut models, selector.as_mut(), mask, &|rows, trajectories, rewritten| {
                        bar.inc(rows);
                        let mut p = progress.lock().unwrap();
                        p.rows += rows;
                        p.trajectories += trajectories;
                        p.rewritten += rewritten;
                        bar.set_message(format!("{} trajectories, {} rewritten", p.trajectories, p.rewritten));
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
    let mut finished = Vec::new();
    for (i, slot) in results.into_iter().enumerate() {
        match slot.into_inner().unwrap() {
            Some(Ok((s, writer))) => {
                summary.add(&s);
                finished.push((writer, i));
            }
            Some(Err(e)) => return Err(e),
            None => {}
        }
    }
    // Everything is complete: move the outputs into place.
    for (writer, i) in finished {
        let writer = writer.expect("a finished shard has a writer");
        if single_file {
            writer.commit(&options.output, options.force)?;
        } else {
            if let Some(parent) = dests[i].parent() {
                std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
            }
            writer.finish_into(&dests[i])?;
        }
    }
    let mut run_provenance = plan.provenance.clone();
    run_provenance["counts"] = json!(summary);
    if let Some(audit_path) = &options.audit {
        audit::merge_parts(&parts, audit_path, manifest.act_dim, &run_provenance.to_string(), options.force)?;
    }
    for part in &parts {
        let _ = std::fs::remove_file(part);
    }
    if single_file {
        drop(staging);
    } else {
        output::replace_dir(staging, &options.output, options.force)?;
    }
    Ok(summary)
}

/// Rows read but not yet written: complete trajectories are cut off its front.
#[derive(Default)]
struct Pending {
    batches: Vec<RecordBatch>,
    first_row: u64,
    obs: Vec<f32>,
    act: Vec<f32>,
    scores: Vec<f32>,
    keys: Vec<TrajectoryKey>,
    starts: Vec<bool>,
}

impl Pending {
    fn rows(&self) -> usize {
        self.keys.len()
    }

    /// Splits off the first `n` rows.
    fn take_front(&mut self, n: usize) -> Pending {
        let mut front = Pending { first_row: self.first_row, ..Default::default() };
        let mut remaining = n;
        let mut rest = Vec::new();
        for batch in self.batches.drain(..) {
            if remaining == 0 {
                rest.push(batch);
            } else if batch.num_rows() <= remaining {
                remaining -= batch.num_rows();
                front.batches.push(batch);
            } else {
                front.batches.push(batch.slice(0, remaining));
                rest.push(batch.slice(remaining, batch.num_rows() - remaining));
                remaining = 0;
            }
        }
        self.batches = rest;
        let od = self.obs.len() / self.rows().max(1);
        let ad = self.act.len() / self.rows().max(1);
        front.obs = self.obs.drain(..n * od).collect();
        front.act = self.act.drain(..n * ad).collect();
        if !self.scores.is_empty() {
            front.scores = self.scores.drain(..n).collect();
        }
        front.keys = self.keys.drain(..n).collect();
        front.starts = self.starts.drain(..n).collect();
        self.first_row += n as u64;
        front
    }

    /// `(start, len)` of each trajectory in these rows.
    fn trajectories(&self) -> Vec<(usize, usize)> {
        let mut out: Vec<(usize, usize)> = Vec::new();
        for (i, &s) in self.starts.iter().enumerate() {
            if s || out.is_empty() {
                out.push((i, 0));
            }
            out.last_mut().unwrap().1 += 1;
        }
        out
    }
}

/// What happens to each group of complete trajectories.
enum Sink<'a> {
    /// Pass one of dataset scope: collect ranks in file order.
    Ranks(&'a mut Vec<f64>),
    /// Select (per trajectory, or from a precomputed mask), rewrite and hand the batches to the
    /// writer thread.
    Write { writer: &'a SyncSender<RecordBatch>, audit: Option<&'a mut AuditPart>, mask: Option<&'a [bool]> },
}

fn shard_key(shard: &Shard, boundaries: &TrajectoryBoundaries) -> String {
    // With an id column the randomness is keyed by the id alone; with end markers trajectories
    // are numbered per file, so the file's name joins the key.
    match boundaries {
        TrajectoryBoundaries::EpisodeColumn(_) => String::new(),
        TrajectoryBoundaries::EndMarkers(_) => shard.relative.to_string_lossy().into_owned(),
    }
}

fn open_shard(plan: &Plan, shard: &Shard) -> Result<(ShardReader, Segmenter)> {
    let roles = &plan.options.roles;
    let reader = ShardReader::open(&shard.path, plan.options.batch_size)?;
    for column in [&roles.observations, &roles.actions] {
        if reader.schema.column_with_name(column).is_none() {
            return Err(Error::file(&shard.path, format!("has no column '{column}' (see --layout and the column flags)")));
        }
    }
    let boundaries = roles.boundaries(&reader.schema).ok_or_else(|| {
        Error::file(&shard.path, format!("has neither a trajectory id column '{}' nor end markers ({})", roles.episode, roles.ends.join(", ")))
    })?;
    Ok((reader, Segmenter::new(boundaries)))
}

/// Streams one shard through `sink`; returns its summary and (when writing) the open writer.
#[allow(clippy::too_many_arguments)]
fn process_shard(
    plan: &Plan,
    shard: &Shard,
    dest: &Path,
    audit_part: Option<&Path>,
    models: &mut Models,
    selector: &mut dyn Selector,
    mask: Option<&[bool]>,
    report: &(dyn Fn(u64, u64, u64) + Sync),
) -> Result<(Summary, Option<LayoutWriter>)> {
    let (reader, segmenter) = open_shard(plan, shard)?;
    let writer = LayoutWriter::create(dest, reader.schema.clone(), &reader.metadata)?;
    let act_dim = plan.bundle.manifest.act_dim;
    let mut audit = audit_part.map(|p| AuditPart::create(p, act_dim)).transpose()?;
    let (summary, mut writer) = std::thread::scope(|scope| {
        let (batches, received) = sync_channel::<RecordBatch>(PIPELINE_DEPTH);
        let encoder = scope.spawn(move || -> Result<LayoutWriter> {
            let mut writer = writer;
            for batch in received {
                writer.write(&batch)?;
            }
            Ok(writer)
        });
        let streamed = stream_shard(plan, shard, reader, segmenter, models, selector, Sink::Write { writer: &batches, audit: audit.as_mut(), mask }, report);
        drop(batches);
        let written = encoder.join().expect("the writer thread panicked");
        // When writing fails the worker only sees a closed channel: the writer's error is the cause.
        match (streamed, written) {
            (Ok(summary), Ok(writer)) => Ok((summary, writer)),
            (_, Err(e)) | (Err(e), _) => Err(e),
        }
    })?;
    if let Some(a) = audit {
        a.close()?;
    }
    let mut provenance = plan.provenance.clone();
    provenance["shard"] = json!(shard.relative.to_string_lossy());
    provenance["counts"] = json!(summary);
    writer.add_metadata(output::PROVENANCE_KEY, provenance.to_string());
    Ok((summary, Some(writer)))
}

#[allow(clippy::too_many_arguments)]
fn stream_shard(
    plan: &Plan,
    shard: &Shard,
    mut reader: ShardReader,
    mut segmenter: Segmenter,
    models: &mut Models,
    selector: &mut dyn Selector,
    mut sink: Sink,
    report: &(dyn Fn(u64, u64, u64) + Sync),
) -> Result<Summary> {
    let m = &plan.bundle.manifest;
    let roles = &plan.options.roles;
    let key_prefix = shard_key(shard, segmenter.boundaries());
    let shard_name = shard.relative.to_string_lossy().into_owned();
    let needs_scores = selector.needs_scores();
    let (obs_dim, act_dim) = (m.obs_dim, m.act_dim);
    let path = shard.path.as_path();
    std::thread::scope(|scope| {
        let (decoded_tx, decoded) = sync_channel::<Result<Decoded>>(PIPELINE_DEPTH);
        // The reader thread: read, decode and segment ahead of the models. It stops at the end of
        // the file, after sending an error, or when the worker hangs up.
        scope.spawn(move || loop {
            let next = reader.next_batch().and_then(|next| next.map(|(batch, first_row)| decode(batch, first_row, path, roles, obs_dim, act_dim, &mut segmenter)).transpose());
            let stop = !matches!(next, Ok(Some(_)));
            if let Some(item) = next.transpose() {
                if decoded_tx.send(item).is_err() {
                    return;
                }
            }
            if stop {
                return;
            }
        });
        let mut pending = Pending::default();
        let mut summary = Summary { shards: 1, ..Default::default() };
        loop {
            // A closed channel is the end of the file: errors arrive as items.
            let next = decoded.recv().ok().transpose()?;
            let at_end = next.is_none();
            if let Some(d) = next {
                if needs_scores {
                    pending.scores.extend(models.scorer.score(&d.obs, &d.act)?);
                }
                if pending.rows() == 0 {
                    pending.first_row = d.first_row;
                }
                pending.obs.extend(d.obs);
                pending.act.extend(d.act);
                pending.keys.extend(d.segments.keys);
                pending.starts.extend(d.segments.starts);
                pending.batches.push(d.batch);
            }
            // Rows before the last trajectory start are complete (at the end, all rows are).
            let cut = if at_end { pending.rows() } else { pending.starts.iter().rposition(|&s| s).unwrap_or(0) };
            if cut > 0 {
                let group = pending.take_front(cut);
                let trajectories_before = summary.trajectories;
                let rewritten = process_group(plan, &shard_name, &key_prefix, group, models, selector, &mut sink, &mut summary)?;
                report(cut as u64, summary.trajectories - trajectories_before, rewritten);
            }
            if at_end {
                return Ok(summary);
            }
        }
    })
}

/// Record batches each stage of a shard's pipeline may run ahead of the next.
const PIPELINE_DEPTH: usize = 2;

/// One record batch as the reader thread hands it over: its vectors decoded and its rows
/// assigned to trajectories.
struct Decoded {
    batch: RecordBatch,
    first_row: u64,
    obs: Vec<f32>,
    act: Vec<f32>,
    segments: Segments,
}

fn decode(batch: RecordBatch, first_row: u64, path: &Path, roles: &ColumnRoles, obs_dim: usize, act_dim: usize, segmenter: &mut Segmenter) -> Result<Decoded> {
    let place = BatchPlace { path, first_row };
    let (obs, _) = columns::vectors(column_of(&batch, &roles.observations, place)?, &roles.observations, Some(obs_dim), place)?;
    let (act, _) = columns::vectors(column_of(&batch, &roles.actions, place)?, &roles.actions, Some(act_dim), place)?;
    let segments = segmenter.assign(&batch, place)?;
    Ok(Decoded { batch, first_row, obs, act, segments })
}

/// Selects, rewrites and emits one group of complete trajectories. Returns rows rewritten.
#[allow(clippy::too_many_arguments)]
fn process_group(
    plan: &Plan,
    shard_name: &str,
    key_prefix: &str,
    group: Pending,
    models: &mut Models,
    selector: &mut dyn Selector,
    sink: &mut Sink,
    summary: &mut Summary,
) -> Result<u64> {
    let m = &plan.bundle.manifest;
    let (od, ad) = (m.obs_dim, m.act_dim);
    let seed = plan.options.seed;
    let trajectories = group.trajectories();
    summary.rows += group.rows() as u64;
    summary.trajectories += trajectories.len() as u64;
    // Selected rows (group-relative), their trajectory, step and rank value.
    let mut selected: Vec<(usize, usize, u64, f64)> = Vec::new();
    let mut rngs = Vec::with_capacity(trajectories.len());
    for (t, &(start, len)) in trajectories.iter().enumerate() {
        let key = &group.keys[start];
        let selection_rng = TrajectoryRng::new(seed, Purpose::RandomSelection, key_prefix, key);
        rngs.push(TrajectoryRng::new(seed, Purpose::Rewrite, key_prefix, key));
        let view = TrajectoryView {
            key,
            obs: &group.obs[start * od..(start + len) * od],
            act: &group.act[start * ad..(start + len) * ad],
            scores: if group.scores.is_empty() { &[] } else { &group.scores[start..start + len] },
            len,
            rng: &selection_rng,
        };
        match sink {
            Sink::Ranks(out) => out.extend(selector.rank(&view)?),
            Sink::Write { mask: Some(mask), .. } => {
                let base = group.first_row as usize + start;
                for step in 0..len {
                    if mask[base + step] {
                        selected.push((start + step, t, step as u64, f64::NAN));
                    }
                }
            }
            Sink::Write { mask: None, .. } => {
                for (step, rank) in selector.select(&view, plan.options.budget)? {
                    selected.push((start + step, t, step as u64, rank));
                }
            }
        }
    }
    let Sink::Write { writer, audit, .. } = sink else {
        return Ok(0);
    };
    // Rewrite in chunks so that K candidates per row stay within a bounded buffer.
    let mut new_actions: Vec<f32> = Vec::with_capacity(selected.len() * ad);
    let mut new_scores: Vec<f32> = Vec::with_capacity(selected.len());
    for chunk in selected.chunks(4096) {
        let targets: Vec<Target> = chunk
            .iter()
            .map(|&(row, t, step, _)| Target { obs: &group.obs[row * od..(row + 1) * od], act: &group.act[row * ad..(row + 1) * ad], rng: &rngs[t], step })
            .collect();
        let (actions, scores) = plan.rewriter.rewrite(models, &targets)?;
        new_actions.extend(actions);
        new_scores.extend(scores);
    }
    let before: Vec<f32> = if group.scores.is_empty() {
        let obs: Vec<f32> = selected.iter().flat_map(|&(r, ..)| group.obs[r * od..(r + 1) * od].iter().copied()).collect();
        let act: Vec<f32> = selected.iter().flat_map(|&(r, ..)| group.act[r * ad..(r + 1) * ad].iter().copied()).collect();
        models.scorer.score(&obs, &act)?
    } else {
        selected.iter().map(|&(r, ..)| group.scores[r]).collect()
    };
    summary.rewritten += selected.len() as u64;
    summary.score_before_sum += before.iter().map(|&s| s as f64).sum::<f64>();
    summary.score_after_sum += new_scores.iter().map(|&s| s as f64).sum::<f64>();

    // Patch the action column batch by batch.
    let action_index = group.batches[0].schema().index_of(&plan.options.roles.actions).expect("checked when opening");
    let mut offset = 0usize;
    let mut cursor = 0usize;
    let mut originals_exact: Vec<Vec<f64>> = Vec::with_capacity(selected.len());
    for batch in &group.batches {
        let end = offset + batch.num_rows();
        let (mut rows, mut values) = (Vec::new(), Vec::new());
        while cursor < selected.len() && selected[cursor].0 < end {
            rows.push(selected[cursor].0 - offset);
            values.extend(new_actions[cursor * ad..(cursor + 1) * ad].iter().map(|&v| v as f64));
            cursor += 1;
        }
        if audit.is_some() {
            let column = batch.column(action_index);
            for &r in &rows {
                originals_exact.push(exact_vector(column, r, ad));
            }
        }
        let patched = columns::patch_vectors(batch.column(action_index), &rows, &values).map_err(|e| Error::arrow("rewriting actions", e))?;
        let mut cols = batch.columns().to_vec();
        cols[action_index] = patched;
        let patched = RecordBatch::try_new(batch.schema(), cols).map_err(|e| Error::arrow("rewriting actions", e))?;
        writer.send(patched).map_err(|_| Error::Runtime("the output writer stopped".into()))?;
        offset = end;
    }
    if let Some(audit) = audit {
        let records: Vec<AuditRecord> = selected
            .iter()
            .enumerate()
            .map(|(i, &(row, t, step, rank))| AuditRecord {
                shard: shard_name.to_string(),
                row: group.first_row + row as u64,
                trajectory: group.keys[trajectories[t].0].to_string(),
                step,
                score_before: before[i],
                score_after: new_scores[i],
                rank,
                original: originals_exact[i].clone(),
                new: new_actions[i * ad..(i + 1) * ad].iter().map(|&v| v as f64).collect(),
            })
            .collect();
        audit.append(&records)?;
    }
    Ok(selected.len() as u64)
}

/// The exact stored values of one vector (float64 children read as float64, so the audit can
/// restore them bit for bit).
fn exact_vector(column: &arrow::array::ArrayRef, row: usize, width: usize) -> Vec<f64> {
    use arrow::array::AsArray;
    use arrow::datatypes::{DataType, Float64Type, Float32Type};
    let (values, start) = match column.data_type() {
        DataType::FixedSizeList(..) => {
            let list = column.as_fixed_size_list();
            (list.values().clone(), list.value_offset(row) as usize)
        }
        DataType::List(_) => {
            let list = column.as_list::<i32>();
            (list.values().clone(), list.value_offsets()[row] as usize)
        }
        _ => {
            let list = column.as_list::<i64>();
            (list.values().clone(), list.value_offsets()[row] as usize)
        }
    };
    match values.data_type() {
        DataType::Float64 => values.as_primitive::<Float64Type>().values()[start..start + width].to_vec(),
        _ => values.as_primitive::<Float32Type>().values()[start..start + width].iter().map(|&v| v as f64).collect(),
    }
}
/// Pass one of dataset scope: ranks of every row, then the global top `budget` as masks.
fn dataset_scope_masks(plan: &Plan, shards: &[Shard], total_rows: u64) -> Result<Vec<Vec<bool>>> {
    let mut models = plan.models()?;
    let mut selector = plan.selector()?;
    let mut ranks_by_shard = Vec::with_capacity(shards.len());
    let bar = crate::progress::stage(total_rows, "ranking");
    for shard in shards {
        let (reader, segmenter) = open_shard(plan, shard)?;
        let mut ranks = Vec::with_capacity(reader.total_rows() as usize);
        stream_shard(plan, shard, reader, segmenter, &mut models, selector.as_mut(), Sink::Ranks(&mut ranks), &|rows, _, _| bar.inc(rows))?;
        ranks_by_shard.push(ranks);
    }
    bar.finish_and_clear();
    let all: Vec<f64> = ranks_by_shard.iter().flatten().copied().collect();
    let count = selection::budget_count(plan.options.budget, all.len());
    let chosen = selection::top_steps(&all, count);
    let mut masks: Vec<Vec<bool>> = ranks_by_shard.iter().map(|r| vec![false; r.len()]).collect();
    let mut bounds = Vec::new();
    let mut acc = 0usize;
    for r in &ranks_by_shard {
        bounds.push(acc);
        acc += r.len();
    }
    for global in chosen {
        let s = bounds.partition_point(|&b| b <= global) - 1;
        masks[s][global - bounds[s]] = true;
    }
    Ok(masks)
}
