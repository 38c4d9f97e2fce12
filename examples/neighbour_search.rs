//! Times the two exact neighbour searches of `--propose neighbours` on a bundle's reference
//! sample (the k-d tree and the scan, src/rewrite/neighbours.rs) and checks that they agree.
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
    let dir = std::path::PathBuf::from(args.first().expect("usage: neighbour_search BUNDLE [QUERIES] [K]"));
    let n: usize = args.get(1).map_or(2000, |v| v.parse().expect("QUERIES is a number"));
    let k: usize = args.get(2).map_or(20, |v| v.parse().expect("K is a number"));
    let bundle = sapa_filter::bundle::load(&dir).unwrap();
    let file = std::fs::File::open(bundle.path_of(sapa_filter::bundle::REFERENCE_FILE)).unwrap();
    let (mut obs, mut trajectory) = (Vec::new(), Vec::new());
    for batch in parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap() {
        let batch = batch.unwrap();
        obs.extend_from_slice(batch.column_by_name("obs").unwrap().as_fixed_size_list().values().as_primitive::<arrow::datatypes::Float32Type>().values());
        trajectory.extend_from_slice(batch.column_by_name("trajectory").unwrap().as_primitive::<arrow::datatypes::UInt64Type>().values());
    }
    let od = bundle.manifest.obs_dim;
    let rows = trajectory.len();
    let queries: Vec<usize> = (0..n.min(rows)).map(|i| i * rows / n.min(rows)).collect();
    println!("{rows} reference rows of {od} dimensions, {} queries, K = {k}", queries.len());
    let mut answers = Vec::new();
    for kind in [SearchKind::Tree, SearchKind::Scan] {
        let index = NeighbourIndex::load_using(&bundle, Some(kind)).unwrap();
        let start = Instant::now();
        let found: Vec<Vec<usize>> = queries.iter().map(|&r| index.nearest_other(&obs[r * od..(r + 1) * od], trajectory[r], k)).collect();
        println!("{:<9} {:>8.1} us a query", index.search_name(), start.elapsed().as_secs_f64() / queries.len() as f64 * 1e6);
        answers.push(found);
    }
    let same = answers[0].iter().zip(&answers[1]).filter(|(a, b)| a == b).count();
    println!("identical answers: {same} of {}", queries.len());
    println!("load picks: {}", NeighbourIndex::load(&bundle).unwrap().search_name());
}
