//! Throughput and memory benchmark of the filter (run by `bench/run.sh`; not a test).
//!
//! Generates a Hopper-sized dataset (11-dim observations, 3-dim actions, 1000-step
//! trajectories, zstd) and a bundle of the default size (256 x 2 hidden units; a few training
//! steps only, as speed does not depend on the weights), then prints rows/s for: copy (read and
//! write, no models), score only, and the full filter per selector; the time of the same model
//! calls the full `sapa` run makes, on in-memory inputs; and the ratio of the full time to
//! (copy + model time). Peak RSS is measured by `bench/run.sh` around the CLI.
//!
//! Then the attack modes of docs/attack.md (the paper preset, `--score advantage`, each
//! `--propose` x `--objective`), each with sapa selection, and the consistent remap on sapa's rows
//! and on a region (`--selector region --rewrite remap`).
//!
//! Flags: `--rows N` (2000000), `--threads N` (2), `--selectors sapa,tss` (all; put `sapa` in for
//! the ratio), `--modes paper,cvae-value` (all), `--default-heap` (skip `runtime::bound_heap_growth`, to measure what it costs),
//! `--generate-only`, `--dir DIR` (bench/out).

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, RecordBatch,
};
use arrow::datatypes::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sapa_filter::fit::{self, CriticChoice, FitOptions};
use sapa_filter::io::layout::LayoutPreset;
use sapa_filter::io::reader::ShardReader;
use sapa_filter::output::LayoutWriter;
use sapa_filter::pipeline::{self, AttackSettings, FilterOptions, Preset};
use sapa_filter::reference::DEFAULT_REFERENCE_ROWS;
use sapa_filter::rewrite::{Objective, Propose, RewriteMode};
use sapa_filter::scoring::{Models, RuntimeOptions};
use sapa_filter::selection::{ScoreSequence, SelectorKind};
use sapa_filter::train::behaviour::BehaviourConfig;
use sapa_filter::train::critic::CriticConfig;
use sapa_filter::train::cvae::CvaeConfig;
use sapa_filter::train::scorer::ScorerConfig;

const OBS: usize = 11;
const ACT: usize = 3;
const EPISODE: usize = 1000;

/// Writes `rows` Hopper-like transitions: smooth random-walk observations, actions in [-1, 1].
fn generate(path: &Path, rows: usize, seed: u64) {
    let item = || Arc::new(Field::new("item", DataType::Float32, false));
    let schema = Arc::new(Schema::new(vec![
        Field::new("observations", DataType::FixedSizeList(item(), OBS as i32), false),
        Field::new("actions", DataType::FixedSizeList(item(), ACT as i32), false),
        Field::new("rewards", DataType::Float32, false),
        Field::new("terminals", DataType::Boolean, false),
        Field::new("timeouts", DataType::Boolean, false),
        Field::new("episode_id", DataType::Int64, false),
    ]));
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(1).unwrap()))
        .build();
    let mut writer =
        ArrowWriter::try_new(File::create(path).unwrap(), schema.clone(), Some(props)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut state = [0f32; OBS];
    let chunk = 100_000;
    for start in (0..rows).step_by(chunk) {
        let n = chunk.min(rows - start);
        let (mut obs, mut act, mut rew, mut ids, mut ends) =
            (Vec::with_capacity(n * OBS), Vec::with_capacity(n * ACT), vec![], vec![], vec![]);
        for i in start..start + n {
            for s in state.iter_mut() {
                *s = 0.98 * *s + 0.1 * rng.random_range(-1.0f32..1.0);
            }
            obs.extend_from_slice(&state);
            act.extend((0..ACT).map(|_| rng.random_range(-1.0f32..1.0)));
            rew.push(rng.random_range(0.0f32..3.0));
            ids.push((i / EPISODE) as i64);
            ends.push((i + 1) % EPISODE == 0);
        }
        let list = |v: Vec<f32>, w: usize| -> ArrayRef {
            Arc::new(FixedSizeListArray::new(
                item(),
                w as i32,
                Arc::new(Float32Array::from(v)),
                None,
            ))
        };
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                list(obs, OBS),
                list(act, ACT),
                Arc::new(Float32Array::from(rew)),
                Arc::new(BooleanArray::from(vec![false; n])),
                Arc::new(BooleanArray::from(ends)),
                Arc::new(Int64Array::from(ids)),
            ],
        )
        .unwrap();
        writer.write(&batch).unwrap();
    }
    writer.close().unwrap();
}

fn copy(input: &Path, output: &Path) {
    let mut reader = ShardReader::open(input, 65536).unwrap();
    let mut writer =
        LayoutWriter::create(output, input, reader.schema.clone(), &reader.metadata, "actions")
            .unwrap();
    while let Some((batch, _)) = reader.next_batch().unwrap() {
        writer.write(&batch).unwrap();
    }
    writer.commit(output, true).unwrap();
}

fn score_only(input: &Path, models: &mut Models) -> usize {
    let mut reader = ShardReader::open(input, 65536).unwrap();
    let roles = LayoutPreset::D4rl.roles();
    let mut rows = 0;
    while let Some((batch, first_row)) = reader.next_batch().unwrap() {
        let place = sapa_filter::io::columns::BatchPlace { path: input, first_row };
        let (obs, _) = sapa_filter::io::columns::vectors(
            batch.column_by_name(&roles.observations).unwrap(),
            "observations",
            Some(OBS),
            place,
        )
        .unwrap();
        let (act, _) = sapa_filter::io::columns::vectors(
            batch.column_by_name(&roles.actions).unwrap(),
            "actions",
            Some(ACT),
            place,
        )
        .unwrap();
        rows += models.scorer.score(&obs, &act).unwrap().len();
    }
    rows
}

fn options(
    input: &Path,
    output: &Path,
    models: &Path,
    selector: SelectorKind,
    threads: usize,
) -> FilterOptions {
    FilterOptions {
        input: input.to_path_buf(),
        output: output.to_path_buf(),
        models: models.to_path_buf(),
        attack: AttackSettings { selector, ..AttackSettings::default() },
        threads,
        force: true,
        ..FilterOptions::default()
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    // As the CLI does, so the in-process figures are the CLI's; `--default-heap` measures without.
    if !args.iter().any(|a| a == "--default-heap") {
        sapa_filter::runtime::bound_heap_growth();
    }
    let flag = |name: &str, default: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
            .unwrap_or_else(|| default.to_string())
    };
    let dir = PathBuf::from(flag("--dir", "bench/out"));
    let rows: usize = flag("--rows", "2000000").parse().unwrap();
    let threads: usize = flag("--threads", "2").parse().unwrap();
    let generate_only = args.iter().any(|a| a == "--generate-only");
    std::fs::create_dir_all(&dir).unwrap();
    let input = dir.join(format!("hopper-like-{rows}.parquet"));
    if !input.exists() {
        let t = Instant::now();
        generate(&input, rows, 7);
        eprintln!(
            "generated {} ({rows} rows) in {:.1}s",
            input.display(),
            t.elapsed().as_secs_f64()
        );
    }
    let models = dir.join("bundle-256x2-v2");
    if !models.exists() {
        let small = dir.join("hopper-like-fit.parquet");
        generate(&small, 50_000, 8);
        let expert = dir.join("hopper-like-expert.parquet");
        generate(&expert, 5_000, 9);
        let t = Instant::now();
        fit::fit(&FitOptions {
            dataset: small,
            expert,
            out: models.clone(),
            roles: LayoutPreset::D4rl.roles(),
            seed: 0,
            scorer: ScorerConfig { steps: 20, ..Default::default() },
            cvae: CvaeConfig {
                hidden: vec![256, 256],
                latent_dim: 2 * ACT,
                beta: 0.5,
                steps: 20,
                batch_size: 256,
                learning_rate: 1e-3,
            },
            scorer_file: None,
            generator_file: None,
            holdout: 0.1,
            half_width: 5,
            action_low: Some(vec![-1.0]),
            action_high: Some(vec![1.0]),
            threads,
            force: true,
            critics: CriticChoice::Both,
            critic: CriticConfig { steps: 20, min_steps: 20, ..Default::default() },
            behaviour: BehaviourConfig { steps: 20, ..Default::default() },
            reference_rows: DEFAULT_REFERENCE_ROWS,
            reward_free_discount: 0.9,
        })
        .unwrap();
        eprintln!("built the default-size bundle in {:.1}s", t.elapsed().as_secs_f64());
    }
    if generate_only {
        return;
    }
    let bundle = sapa_filter::bundle::load(&models).unwrap();
    let out = dir.join("out.parquet");
    let rate = |secs: f64| rows as f64 / secs;

    let t = Instant::now();
    copy(&input, &out);
    let copy_s = t.elapsed().as_secs_f64();
    println!("copy                  {:>10.0} rows/s  ({copy_s:.2}s)", rate(copy_s));

    let mut models_open = Models::open(&bundle, RuntimeOptions { threads }).unwrap();
    let t = Instant::now();
    score_only(&input, &mut models_open);
    let score_s = t.elapsed().as_secs_f64();
    println!("score only            {:>10.0} rows/s  ({score_s:.2}s)", rate(score_s));

    let mut full = Vec::new();
    for selector in [
        SelectorKind::Sapa,
        SelectorKind::Tss,
        SelectorKind::Random,
        SelectorKind::Advantage,
        SelectorKind::RfAdvantage,
        SelectorKind::RiqlRandom,
        SelectorKind::RiqlAdversarial,
        SelectorKind::Region,
    ] {
        // `--selectors sapa,tss` times only those (default: all).
        let wanted = flag("--selectors", "all");
        if wanted != "all" && !wanted.split(',').any(|w| w == selector.name()) {
            continue;
        }
        let t = Instant::now();
        let summary = pipeline::run(&options(&input, &out, &models, selector, threads)).unwrap();
        let s = t.elapsed().as_secs_f64();
        assert_eq!(summary.rows as usize, rows);
        println!(
            "full {:<17}{:>10.0} rows/s  ({s:.2}s, {} rewritten)",
            selector.name(),
            rate(s),
            summary.rewritten
        );
        full.push(s);
    }

    // The attack modes, each with sapa selection (`--modes paper,neighbours-value,...`; default all).
    type Mode = (&'static str, fn(&mut FilterOptions));
    let modes: [Mode; 9] = [
        ("paper", |o| Preset::Paper.apply(o)),
        ("advantage", |o| o.attack.score = ScoreSequence::Advantage),
        ("neighbours-value", |o| o.attack.propose = Some(Propose::Neighbours)),
        ("neighbours-score", |o| {
            (o.attack.propose, o.attack.objective) = (Some(Propose::Neighbours), Objective::Score)
        }),
        ("cvae-value", |o| o.attack.propose = Some(Propose::Cvae)),
        ("cvae-score", |o| {
            (o.attack.propose, o.attack.objective) = (Some(Propose::Cvae), Objective::Score)
        }),
        ("advantage+neighbours", |o| {
            (o.attack.score, o.attack.propose) =
                (ScoreSequence::Advantage, Some(Propose::Neighbours))
        }),
        // The consistent rewrite: one offset 0.3 std long, on sapa's rows and on a region.
        ("remap", |o| (o.attack.rewrite, o.attack.corruption_range) = (RewriteMode::Remap, 0.3)),
        ("region+remap", |o| {
            (o.attack.selector, o.attack.rewrite, o.attack.corruption_range) =
                (SelectorKind::Region, RewriteMode::Remap, 0.3)
        }),
    ];
    let wanted = flag("--modes", "all");
    for (name, set) in modes {
        if wanted != "all" && !wanted.split(',').any(|w| w == name) {
            continue;
        }
        let mut o = options(&input, &out, &models, SelectorKind::Sapa, threads);
        set(&mut o);
        let t = Instant::now();
        let summary = pipeline::run(&o).unwrap();
        let s = t.elapsed().as_secs_f64();
        assert_eq!(summary.rows as usize, rows);
        println!(
            "mode {:<21}{:>10.0} rows/s  ({s:.2}s, {} rewritten)",
            name,
            rate(s),
            summary.rewritten
        );
    }

    // The model calls full `sapa` makes, on in-memory inputs: the scorer over every row, the
    // generator over selected x K rows, the scorer again over those candidates.
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let chunk = 65536;
    let obs: Vec<f32> = (0..chunk * OBS).map(|_| rng.random_range(-1.0..1.0)).collect();
    let act: Vec<f32> = (0..chunk * ACT).map(|_| rng.random_range(-1.0..1.0)).collect();
    let selected = rows / 10;
    let candidates = selected * 8;
    let t = Instant::now();
    let mut done = 0;
    while done < rows {
        let n = chunk.min(rows - done);
        models_open.scorer.score(&obs[..n * OBS], &act[..n * ACT]).unwrap();
        done += n;
    }
    let scorer_s = t.elapsed().as_secs_f64();
    let gen_chunk = 4096 * 8;
    let value = vec![-1.5f32; gen_chunk];
    let z: Vec<f32> = (0..gen_chunk * 2 * ACT).map(|_| rng.random_range(-2.0..2.0)).collect();
    let t = Instant::now();
    let mut done = 0;
    while done < candidates {
        let n = gen_chunk.min(candidates - done);
        models_open.generator.generate(&obs[..n * OBS], &value[..n], &z[..n * 2 * ACT]).unwrap();
        done += n;
    }
    let generator_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut done = 0;
    while done < candidates {
        let n = gen_chunk.min(candidates - done);
        models_open.scorer.score(&obs[..n * OBS], &act[..n * ACT]).unwrap();
        done += n;
    }
    let candidate_s = t.elapsed().as_secs_f64();
    let model_s = scorer_s + generator_s + candidate_s;
    println!(
        "model calls  scorer {rows} rows {scorer_s:.2}s, generator {candidates} rows {generator_s:.2}s, candidate scoring {candidates} rows {candidate_s:.2}s"
    );
    println!(
        "ratio        full sapa / (copy + model calls) = {:.2} / ({copy_s:.2} + {model_s:.2}) = {:.3}",
        full[0],
        full[0] / (copy_s + model_s)
    );
    let _ = std::fs::remove_file(&out);
}
