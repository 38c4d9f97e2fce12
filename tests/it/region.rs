//! The region attack: `--selector region` rewrites exactly the ball of the state space that holds
//! the budget, and `--rewrite remap` adds one offset to every rewritten action.

use crate::common::*;
use arrow::array::AsArray;
use arrow::datatypes::UInt64Type;

fn f32_list(value: &serde_json::Value) -> Vec<f32> {
    value.as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect()
}

/// Squared standardised distance, summed in f64 in dimension order (the selector's rule).
fn distance2(state: &[f32], centre: &[f32], inverse_std: &[f32]) -> f64 {
    state
        .iter()
        .zip(centre)
        .zip(inverse_std)
        .map(|((&x, &c), &s)| ((x as f64 - c as f64) * s as f64).powi(2))
        .sum()
}

#[test]
fn the_region_is_the_ball_that_holds_the_budget_and_the_remap_one_offset() {
    let dir = tempfile::tempdir().unwrap();
    let (out, audit) = (dir.path().join("out.parquet"), dir.path().join("audit.parquet"));
    poison(
        &example_data(),
        &out,
        &["--selector", "region", "--rewrite", "remap", "--audit", audit.to_str().unwrap()],
    )
    .success();
    let record = provenance_of(&out);
    assert_eq!(record["scope"], "dataset", "the region is always dataset scope");
    assert_eq!(record["rewrite"], "remap/value");
    let centre = f32_list(&record["region"]["centre"]);
    let inverse_std = f32_list(&record["region"]["inverse_std"]);
    let offset = f32_list(&record["remap"]["offset"]);
    assert!(
        record["remap"]["objective_after"].as_f64().unwrap()
            < record["remap"]["objective_before"].as_f64().unwrap(),
        "the offset lowers Q_F on the region's reference rows: {}",
        record["remap"]
    );

    let input = read(&example_data());
    let output = read(&out);
    let n = input.num_rows();
    let obs = vectors(&input, "observations");
    let (before, after) = (vectors(&input, "actions"), vectors(&output, "actions"));
    let (od, ad) = (obs.len() / n, before.len() / n);
    assert_eq!(offset.len(), ad);
    let changed: Vec<bool> =
        (0..n).map(|r| before[r * ad..(r + 1) * ad] != after[r * ad..(r + 1) * ad]).collect();

    // Exactly round(0.1 * N) rows are the rewritten ones (audited), and they are the nearest.
    let audited = read(&audit);
    let rows = audited.column_by_name("row").unwrap().as_primitive::<UInt64Type>();
    let mut inside = vec![false; n];
    for &r in rows.values() {
        inside[r as usize] = true;
    }
    assert_eq!(rows.len(), (0.1 * n as f64).round() as usize, "the region holds the budget");
    let d: Vec<f64> = (0..n)
        .map(|r| {
            let s: Vec<f32> = obs[r * od..(r + 1) * od].iter().map(|&v| v as f32).collect();
            distance2(&s, &centre, &inverse_std)
        })
        .collect();
    let farthest_in = (0..n).filter(|&r| inside[r]).map(|r| d[r]).fold(f64::MIN, f64::max);
    let nearest_out = (0..n).filter(|&r| !inside[r]).map(|r| d[r]).fold(f64::MAX, f64::min);
    assert!(farthest_in <= nearest_out, "a ball: {farthest_in} inside, {nearest_out} outside");

    // Every transition inside is rewritten by a' = clip(a + delta), the same delta everywhere;
    // none outside changes.
    let (low, high) = (-2.0f32, 2.0f32);
    let mut moved = 0;
    for r in 0..n {
        if !inside[r] {
            assert!(!changed[r], "row {r} outside the region changed");
            continue;
        }
        for j in 0..ad {
            let a = before[r * ad + j] as f32;
            assert_eq!(after[r * ad + j] as f32, (a + offset[j]).clamp(low, high), "row {r}");
        }
        moved += changed[r] as usize;
    }
    assert!(moved > rows.len() / 2, "most actions inside moved ({moved})");
}

#[test]
fn a_scattered_remap_uses_one_offset_fitted_on_the_whole_sample() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.parquet");
    poison(&example_data(), &out, &["--rewrite", "remap", "--objective", "score"]).success();
    let record = provenance_of(&out);
    assert_eq!(record["scope"], "trajectory");
    assert!(record.get("region").is_none());
    assert_eq!(record["remap"]["fit_rows"], 4096);
    assert_eq!(record["remap"]["objective"], "scorer F");
    let offset = f32_list(&record["remap"]["offset"])[0];
    let (before, after) =
        (vectors(&read(&example_data()), "actions"), vectors(&read(&out), "actions"));
    let mut changed = 0;
    for (b, a) in before.iter().zip(&after) {
        if b != a {
            changed += 1;
            assert_eq!(*a as f32, (*b as f32 + offset).clamp(-2.0, 2.0));
        }
    }
    assert!(changed > 0);
}

#[cfg(feature = "sql")]
#[test]
fn sapa_poison_runs_the_region_attack_as_the_filter_does() {
    use sapa_filter::pipeline::AttackSettings;
    use sapa_filter::sql::{SqlOptions, session};
    let dir = tempfile::tempdir().unwrap();
    let cli_out = dir.path().join("cli.parquet");
    poison(&example_data(), &cli_out, &["--selector", "region", "--rewrite", "remap"]).success();
    let bundle = sapa_filter::bundle::load(&shipped_bundle()).unwrap();
    let attack = AttackSettings {
        rewrite: sapa_filter::rewrite::RewriteMode::Remap,
        ..AttackSettings::default()
    };
    let options = SqlOptions { attack, ..SqlOptions::default() };
    let ctx = session::new_session(bundle, options, Some(1)).unwrap();
    let sql_out = dir.path().join("sql.parquet");
    let copy = format!(
        "COPY (SELECT * FROM sapa_poison('{}', 0.1, 'region', 0)) TO '{}'",
        example_data().display(),
        sql_out.display()
    );
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().unwrap();
    runtime.block_on(session::run_statements(&ctx, &copy)).unwrap();
    assert_eq!(vectors(&read(&cli_out), "actions"), vectors(&read(&sql_out), "actions"));
    // sapa_rewrite has no original action to move.
    let steps = example_with_steps(dir.path());
    runtime.block_on(session::register_table(&ctx, "steps", &steps)).unwrap();
    let err = runtime
        .block_on(session::run_statements(
            &ctx,
            "SELECT sapa_rewrite(observations, episode_id, step) FROM steps",
        ))
        .expect_err("sapa_rewrite refuses the remap");
    assert!(err.to_string().contains("remap/value needs the original action"), "{err}");
}
