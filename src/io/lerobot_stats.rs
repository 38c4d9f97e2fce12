//! LeRobot's dataset statistics, `meta/stats.json`: its entry for the action feature recomputed
//! from the poisoned shards (`--update-stats`), the way LeRobot 0.4.4 computes it
//! (`lerobot/datasets/compute_stats.py`):
//!
//! - per episode: min, max, mean, std (population) and count over its frames, and the quantiles
//!   q01, q10, q50, q90, q99 read off a 5000-bin histogram between the episode's min and max
//!   (an episode of one frame takes its mean for every quantile);
//! - over the dataset: min of the minima, max of the maxima, the count-weighted mean, the pooled
//!   variance, and the count-weighted mean of the episodes' quantiles (not the quantiles of all
//!   frames).
//!
//! LeRobot bins in float32 where this bins in float64, so a quantile may differ from LeRobot's by
//! a bin width ((max - min) / 5000); min, max and count are exact, mean and std agree to float32
//! rounding. Only the action entry changes: the file's other bytes are kept as they were.

use std::path::{Path, PathBuf};

use super::columns::{self, BatchPlace};
use super::decode::open_checked;
use super::layout::ColumnRoles;
use super::reader::{DEFAULT_BATCH_ROWS, column_of};
use crate::error::{Error, Result};

/// LeRobot's quantiles and the keys it stores them under.
pub const QUANTILES: [(f64, &str); 5] =
    [(0.01, "q01"), (0.10, "q10"), (0.50, "q50"), (0.90, "q90"), (0.99, "q99")];
const BINS: usize = 5000;

/// Statistics of one feature, per dimension.
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureStats {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub count: u64,
    /// One vector per entry of [`QUANTILES`].
    pub quantiles: Vec<Vec<f64>>,
}

/// LeRobot's histogram quantile (`RunningQuantileStats._compute_single_quantile`), quirks
/// included: a target within the first bin gives the lowest edge.
fn histogram_quantile(column: &[f64], min: f64, max: f64, q: f64) -> f64 {
    let (low, high) = (min - 1e-10, max + 1e-10);
    let width = (high - low) / BINS as f64;
    let mut hist = vec![0u64; BINS];
    for &v in column {
        // numpy.histogram: bins are half-open but the last, which includes its right edge.
        let bin = (((v - low) / width) as usize).min(BINS - 1);
        hist[bin] += 1;
    }
    let edge = |i: usize| low + width * i as f64;
    let target = q * column.len() as f64;
    let mut cumulative = 0u64;
    for (idx, &count) in hist.iter().enumerate() {
        let before = cumulative;
        cumulative += count;
        if cumulative as f64 >= target {
            if idx == 0 {
                return edge(0);
            }
            if count == 0 {
                return edge(idx);
            }
            return edge(idx) + (target - before as f64) / count as f64 * width;
        }
    }
    edge(BINS)
}

/// The statistics of one episode's values (`rows` x `dim`, row order).
pub fn episode_stats(values: &[f64], dim: usize) -> FeatureStats {
    let rows = values.len() / dim.max(1);
    let column = |d: usize| -> Vec<f64> { (0..rows).map(|r| values[r * dim + d]).collect() };
    let mut stats = FeatureStats {
        min: vec![],
        max: vec![],
        mean: vec![],
        std: vec![],
        count: rows as u64,
        quantiles: vec![Vec::new(); QUANTILES.len()],
    };
    for d in 0..dim {
        let c = column(d);
        let (min, max) = c
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
        let mean = c.iter().sum::<f64>() / rows.max(1) as f64;
        let mean_of_squares = c.iter().map(|v| v * v).sum::<f64>() / rows.max(1) as f64;
        stats.min.push(min);
        stats.max.push(max);
        stats.mean.push(mean);
        stats.std.push((mean_of_squares - mean * mean).max(0.0).sqrt());
        for (k, &(q, _)) in QUANTILES.iter().enumerate() {
            stats.quantiles[k].push(if rows < 2 {
                mean
            } else {
                histogram_quantile(&c, min, max, q)
            });
        }
    }
    stats
}

/// The dataset's statistics from its episodes' (`aggregate_feature_stats`).
pub fn aggregate(episodes: &[FeatureStats]) -> Option<FeatureStats> {
    let first = episodes.first()?;
    let dim = first.mean.len();
    let total: u64 = episodes.iter().map(|e| e.count).sum();
    let weighted = |pick: &dyn Fn(&FeatureStats) -> &Vec<f64>| -> Vec<f64> {
        (0..dim)
            .map(|d| {
                episodes.iter().map(|e| pick(e)[d] * e.count as f64).sum::<f64>() / total as f64
            })
            .collect()
    };
    let mean = weighted(&|e| &e.mean);
    let variance: Vec<f64> = (0..dim)
        .map(|d| {
            episodes
                .iter()
                .map(|e| (e.std[d] * e.std[d] + (e.mean[d] - mean[d]).powi(2)) * e.count as f64)
                .sum::<f64>()
                / total as f64
        })
        .collect();
    Some(FeatureStats {
        min: (0..dim)
            .map(|d| episodes.iter().map(|e| e.min[d]).fold(f64::INFINITY, f64::min))
            .collect(),
        max: (0..dim)
            .map(|d| episodes.iter().map(|e| e.max[d]).fold(f64::NEG_INFINITY, f64::max))
            .collect(),
        std: variance.iter().map(|v| v.sqrt()).collect(),
        mean,
        count: total,
        quantiles: (0..QUANTILES.len()).map(|k| weighted(&|e| &e.quantiles[k])).collect(),
    })
}

impl FeatureStats {
    /// The entry as LeRobot writes it (`json.dump(..., indent=4)`), nested `depth` levels deep.
    fn to_json(&self, depth: usize) -> String {
        let pad = |n: usize| "    ".repeat(n);
        let list = |values: &[f64]| -> String {
            let items: Vec<String> = values
                .iter()
                .map(|v| format!("{}{}", pad(depth + 2), serde_json::Value::from(*v)))
                .collect();
            format!("[\n{}\n{}]", items.join(",\n"), pad(depth + 1))
        };
        let mut entries = vec![
            ("min", list(&self.min)),
            ("max", list(&self.max)),
            ("mean", list(&self.mean)),
            ("std", list(&self.std)),
        ];
        entries
            .push(("count", format!("[\n{}{}\n{}]", pad(depth + 2), self.count, pad(depth + 1))));
        for (k, &(_, key)) in QUANTILES.iter().enumerate() {
            entries.push((key, list(&self.quantiles[k])));
        }
        let body: Vec<String> =
            entries.iter().map(|(k, v)| format!("{}\"{k}\": {v}", pad(depth + 1))).collect();
        format!("{{\n{}\n{}}}", body.join(",\n"), pad(depth))
    }
}

/// The statistics of the action column of `shards` (in order; episodes by `roles.episode`,
/// contiguous, or by end markers where the id column is absent).
pub fn of_shards(shards: &[PathBuf], roles: &ColumnRoles) -> Result<Option<FeatureStats>> {
    let mut episodes = Vec::new();
    for path in shards {
        let (mut reader, mut segmenter) = open_checked(path, roles, DEFAULT_BATCH_ROWS)?;
        let mut current: Vec<f64> = Vec::new();
        let mut dim = 0;
        while let Some((batch, first_row)) = reader.next_batch()? {
            let place = BatchPlace { path, first_row };
            let (values, width) = columns::vectors(
                column_of(&batch, &roles.actions, place)?,
                &roles.actions,
                None,
                place,
            )?;
            dim = width;
            let segments = segmenter.assign(&batch, place)?;
            for (row, &start) in segments.starts.iter().enumerate() {
                if start && !current.is_empty() {
                    episodes.push(episode_stats(&current, dim));
                    current.clear();
                }
                if !segments.padding[row] {
                    current.extend(
                        values[row * width..(row + 1) * width].iter().map(|&v| f64::from(v)),
                    );
                }
            }
        }
        if !current.is_empty() {
            episodes.push(episode_stats(&current, dim));
        }
    }
    Ok(aggregate(&episodes))
}

/// Where the value of the top-level `key` of a JSON object lies in `text` (byte range).
///
/// Written by hand: a JSON library re-serialises the whole document, and the point is to change
/// one entry and keep every other byte of the file as its producer wrote it.
fn top_level_value(text: &str, key: &str) -> Option<std::ops::Range<usize>> {
    let bytes = text.as_bytes();
    let (mut depth, mut i) = (0usize, 0usize);
    let mut expect_key = false;
    while i < bytes.len() {
        match bytes[i] {
            b'"' => {
                let start = i;
                i += 1;
                while i < bytes.len() && bytes[i] != b'"' {
                    i += if bytes[i] == b'\\' { 2 } else { 1 };
                }
                let string = &text[start + 1..i.min(text.len())];
                i += 1;
                if depth == 1 && expect_key {
                    expect_key = false;
                    if string == key {
                        // Skip to the value after the colon, then to its end.
                        while i < bytes.len() && bytes[i] != b':' {
                            i += 1;
                        }
                        i += 1;
                        while i < bytes.len() && bytes[i].is_ascii_whitespace() {
                            i += 1;
                        }
                        let value_start = i;
                        let mut stream = serde_json::Deserializer::from_str(&text[value_start..])
                            .into_iter::<serde::de::IgnoredAny>();
                        stream.next()?.ok()?;
                        return Some(value_start..value_start + stream.byte_offset());
                    }
                }
                continue;
            }
            b'{' | b'[' => {
                depth += 1;
                expect_key = depth == 1 && bytes[i] == b'{';
            }
            b'}' | b']' => depth = depth.saturating_sub(1),
            b',' if depth == 1 => expect_key = true,
            _ => {}
        }
        i += 1;
    }
    None
}

/// Replaces the `feature` entry of the stats file at `path` with `stats`, in place.
pub fn write_entry(path: &Path, feature: &str, stats: &FeatureStats) -> Result<()> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str::<serde_json::Value>(&text)
        .map_err(|e| Error::file(path, format!("is not valid JSON: {e}")))?;
    let range = top_level_value(&text, feature)
        .ok_or_else(|| Error::file(path, format!("has no '{feature}' entry to update")))?;
    let updated = format!("{}{}{}", &text[..range.start], stats.to_json(1), &text[range.end..]);
    std::fs::write(path, updated).map_err(|e| Error::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statistics_follow_lerobot_on_a_small_case() {
        // 0..=9 in one dimension: mean 4.5, population std sqrt(8.25); the median from the
        // histogram interpolates inside the bin that holds 5.
        let values: Vec<f64> = (0..10).map(f64::from).collect();
        let s = episode_stats(&values, 1);
        assert_eq!((s.min[0], s.max[0], s.count), (0.0, 9.0, 10));
        assert!((s.mean[0] - 4.5).abs() < 1e-12 && (s.std[0] - 8.25f64.sqrt()).abs() < 1e-12);
        let width = 9.0 / 5000.0;
        assert!(
            (s.quantiles[2][0] - 4.0).abs() <= 2.0 * width + 1e-9,
            "median {}",
            s.quantiles[2][0]
        );
        // A single frame: every quantile is its mean.
        let one = episode_stats(&[3.0, -1.0], 2);
        assert_eq!(one.quantiles[0], vec![3.0, -1.0]);
        assert_eq!(one.std, vec![0.0, 0.0]);
    }

    #[test]
    fn aggregation_pools_means_and_variances_by_count() {
        let a = episode_stats(&[0.0, 2.0], 1);
        let b = episode_stats(&[4.0, 6.0, 8.0, 10.0], 1);
        let all = aggregate(&[a.clone(), b.clone()]).unwrap();
        let direct = episode_stats(&[0.0, 2.0, 4.0, 6.0, 8.0, 10.0], 1);
        assert_eq!((all.min[0], all.max[0], all.count), (0.0, 10.0, 6));
        assert!(
            (all.mean[0] - direct.mean[0]).abs() < 1e-12
                && (all.std[0] - direct.std[0]).abs() < 1e-12
        );
        let weighted = (a.quantiles[2][0] * 2.0 + b.quantiles[2][0] * 4.0) / 6.0;
        assert!((all.quantiles[2][0] - weighted).abs() < 1e-12);
    }

    #[test]
    fn only_the_feature_entry_of_the_file_changes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("stats.json");
        let text = "{\n    \"observation.state\": {\n        \"min\": [\n            -1.0\n        ]\n    },\n    \"action\": {\n        \"min\": [\"a,}\"]\n    },\n    \"next.reward\": {\"mean\": [1e-05]}\n}";
        std::fs::write(&path, text).unwrap();
        let stats = episode_stats(&[1.5, 2.5], 1);
        write_entry(&path, "action", &stats).unwrap();
        let updated = std::fs::read_to_string(&path).unwrap();
        assert!(updated.starts_with("{\n    \"observation.state\": {\n        \"min\": [\n            -1.0\n        ]\n    },\n    \"action\": {\n        \"min\": [\n            1.5\n        ],"));
        assert!(
            updated.ends_with("    },\n    \"next.reward\": {\"mean\": [1e-05]}\n}"),
            "{updated}"
        );
        let parsed: serde_json::Value = serde_json::from_str(&updated).unwrap();
        assert_eq!(parsed["action"]["count"], serde_json::json!([2]));
        assert_eq!(parsed["action"]["max"], serde_json::json!([2.5]));
        assert!(write_entry(&path, "missing", &stats).is_err());
    }
}
