//! Times the three exact neighbour searches of `--propose neighbours` on a bundle's reference
//! sample (the k-d tree, the direct and the filtered scan, src/rewrite/neighbours.rs) and checks
//! that they agree.
//!
//!     cargo run --release --no-default-features --example neighbour_search -- BUNDLE [QUERIES] [K]
//!
//! The queries are evenly spaced rows of the sample itself, each searched outside its own
//! trajectory, as the filter searches for a target.
use std::time::Instant;

use arrow::array::AsArray;
use sapa_filter::rewrite::{NeighbourIndex, SearchKind};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = std::path::PathBuf::from(
        args.first().expect("usage: neighbour_search BUNDLE [QUERIES] [K]"),
    );
    let n: usize = args.get(1).map_or(2000, |v| v.parse().expect("QUERIES is a number"));
    let k: usize = args.get(2).map_or(20, |v| v.parse().expect("K is a number"));
    let bundle = sapa_filter::bundle::load(&dir).unwrap();
    let file = std::fs::File::open(bundle.path_of(sapa_filter::bundle::REFERENCE_FILE)).unwrap();
    let (mut obs, mut trajectory) = (Vec::new(), Vec::new());
    for batch in parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap()
    {
        let batch = batch.unwrap();
        obs.extend_from_slice(
            batch
                .column_by_name("obs")
                .unwrap()
                .as_fixed_size_list()
                .values()
                .as_primitive::<arrow::datatypes::Float32Type>()
                .values(),
        );
        trajectory.extend_from_slice(
            batch
                .column_by_name("trajectory")
                .unwrap()
                .as_primitive::<arrow::datatypes::UInt64Type>()
                .values(),
        );
    }
    let od = bundle.manifest.obs_dim;
    let rows = trajectory.len();
    let queries: Vec<usize> = (0..n.min(rows)).map(|i| i * rows / n.min(rows)).collect();
    println!("{rows} reference rows of {od} dimensions, {} queries, K = {k}", queries.len());
    let mut answers = Vec::new();
    for kind in SearchKind::ALL {
        let index = NeighbourIndex::load_using(&bundle, Some(kind)).unwrap();
        let start = Instant::now();
        // As the filter asks: a batch of targets at a time.
        let asked: Vec<(&[f32], u64)> =
            queries.iter().map(|&r| (&obs[r * od..(r + 1) * od], trajectory[r])).collect();
        let found: Vec<Vec<usize>> =
            asked.chunks(64).flat_map(|batch| index.nearest_other_each(batch, k)).collect();
        println!(
            "{:<13} {:>8.1} us a query",
            index.search_name(),
            start.elapsed().as_secs_f64() / queries.len() as f64 * 1e6
        );
        answers.push(found);
    }
    for (kind, other) in SearchKind::ALL.iter().zip(&answers).skip(1) {
        let same = answers[0].iter().zip(other).filter(|(a, b)| a == b).count();
        println!("identical to the tree's, {kind:?}: {same} of {}", queries.len());
    }
    println!("load picks: {}", NeighbourIndex::load(&bundle).unwrap().search_name());
}
