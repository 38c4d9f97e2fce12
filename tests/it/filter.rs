//! Integration tests of `sapa-filter IN OUT`: the promises of SPEC sections 1, 4, 5 and 6.

use std::path::Path;

use crate::common::*;
use arrow::array::{Array, AsArray};
use predicates::str::contains;

/// (length, rows whose action differs) of each trajectory, in order of appearance.
fn changed_per_trajectory(
    before: &arrow::array::RecordBatch,
    after: &arrow::array::RecordBatch,
    act: &str,
    id: &str,
) -> Vec<(String, (usize, usize))> {
    let (a, b) = (vectors(before, act), vectors(after, act));
    let ids =
        arrow::compute::cast(before.column_by_name(id).unwrap(), &arrow::datatypes::DataType::Utf8)
            .unwrap();
    let ids = ids.as_string::<i32>();
    let width = a.len() / before.num_rows();
    let mut out: Vec<(String, (usize, usize))> = Vec::new();
    for row in 0..before.num_rows() {
        let id = ids.value(row).to_string();
        if out.last().is_none_or(|(last, _)| *last != id) {
            out.push((id, (0, 0)));
        }
        let entry = &mut out.last_mut().unwrap().1;
        entry.0 += 1;
        if a[row * width..(row + 1) * width] != b[row * width..(row + 1) * width] {
            entry.1 += 1;
        }
    }
    out
}

/// The schema without the provenance entry that the filter adds to the key-value metadata
/// (arrow's Parquet reader surfaces key-value metadata as schema metadata).
fn without_provenance(schema: &arrow::datatypes::Schema) -> arrow::datatypes::Schema {
    let mut metadata = schema.metadata().clone();
    metadata.remove("sapa.provenance");
    schema.clone().with_metadata(metadata)
}

#[test]
fn example_data_keeps_everything_but_the_budgeted_actions() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.parquet");
    poison(&example_data(), &out, &["--seed", "3"]).success().stderr(contains("actions rewritten"));
    let (before, after) = (read(&example_data()), read(&out));
    assert_eq!(before.num_rows(), after.num_rows());
    assert_eq!(
        *before.schema(),
        without_provenance(&after.schema()),
        "schema, field and schema metadata are kept"
    );
    for (i, field) in before.schema().fields().iter().enumerate() {
        if field.name() != "actions" {
            assert_eq!(before.column(i), after.column(i), "column {} is untouched", field.name());
        }
    }
    for (id, (len, changed)) in changed_per_trajectory(&before, &after, "actions", "episode_id") {
        // Every example trajectory has 200 steps: its share of the budget is exactly 20.
        assert_eq!(changed, len / 10, "trajectory {id}: exactly 0.1 * {len} actions change");
    }
    // Same rows per row group and the input's codec; provenance recorded.
    let (mi, mo) = (metadata(&example_data()), metadata(&out));
    let groups = |m: &parquet::file::metadata::ParquetMetaData| {
        m.row_groups().iter().map(|g| g.num_rows()).collect::<Vec<_>>()
    };
    assert_eq!(groups(&mi), groups(&mo));
    assert_eq!(mi.row_group(0).column(0).compression(), mo.row_group(0).column(0).compression());
    let kv = mo.file_metadata().key_value_metadata().unwrap();
    let provenance =
        kv.iter().find(|k| k.key == "sapa.provenance").and_then(|k| k.value.clone()).unwrap();
    let p: serde_json::Value = serde_json::from_str(&provenance).unwrap();
    assert_eq!(p["selector"], "sapa");
    assert_eq!(p["seed"], 3);
    assert_eq!(p["counts"]["rewritten"], 4000);
}

#[test]
fn rewritten_actions_stay_in_bounds_and_score_lower() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.parquet");
    let assert = poison(&example_data(), &out, &[]).success();
    let stderr = String::from_utf8(assert.get_output().stderr.clone()).unwrap();
    let line = stderr.lines().find(|l| l.starts_with("mean scorer value")).expect("summary line");
    let numbers: Vec<f64> = line
        .split(|c: char| !(c.is_ascii_digit() || c == '.'))
        .filter_map(|s| s.parse().ok())
        .collect();
    assert!(numbers[1] < numbers[0], "rewrites lower the scorer's value: {line}");
    assert!(vectors(&read(&out), "actions").iter().all(|a| (-2.0..=2.0).contains(a)));
}

#[test]
fn output_is_byte_identical_across_threads_jobs_and_batch_sizes() {
    let dir = tempfile::tempdir().unwrap();
    let runs: [&[&str]; 4] = [
        &["--threads", "1"],
        &["--threads", "2"],
        &["--threads", "1", "--batch-size", "777"],
        &["--threads", "2", "--batch-size", "4096", "--jobs", "2"],
    ];
    let mut outputs = Vec::new();
    for (i, extra) in runs.iter().enumerate() {
        let out = dir.path().join(format!("out{i}.parquet"));
        poison(&example_data(), &out, extra).success();
        outputs.push(std::fs::read(&out).unwrap());
    }
    for (i, o) in outputs.iter().enumerate().skip(1) {
        assert!(o == &outputs[0], "run {i} ({:?}) differs from run 0", runs[i]);
    }
}

#[test]
fn different_seeds_give_different_rewrites() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.parquet"), dir.path().join("b.parquet"));
    poison(&example_data(), &a, &["--seed", "1"]).success();
    poison(&example_data(), &b, &["--seed", "2"]).success();
    assert_ne!(vectors(&read(&a), "actions"), vectors(&read(&b), "actions"));
}

#[test]
fn restore_gives_back_the_input_actions_exactly() {
    let dir = tempfile::tempdir().unwrap();
    for float64 in [false, true] {
        let input = dir.path().join(format!("in-{float64}.parquet"));
        let mut fixture = Fixture::new(vec![50, 120, 7, 200]);
        fixture.float64 = float64;
        fixture.write(&input);
        let (out, audit, restored) = (
            dir.path().join("p.parquet"),
            dir.path().join("audit.parquet"),
            dir.path().join("r.parquet"),
        );
        poison(&input, &out, &["--audit", audit.to_str().unwrap(), "--rewrite", "box", "--force"])
            .success();
        assert_ne!(vectors(&read(&input), "actions"), vectors(&read(&out), "actions"));
        sapa()
            .arg("restore")
            .arg(&out)
            .arg("--audit")
            .arg(&audit)
            .arg(&restored)
            .arg("--force")
            .assert()
            .success();
        let (a, b) = (read(&input), read(&restored));
        assert_eq!(a, b, "restored table equals the input (float64: {float64})");
        let audit_rows = read(&audit).num_rows();
        assert_eq!(audit_rows, budget_shares(&[50, 120, 7, 200], 0.1).iter().sum::<usize>());
    }
}

#[test]
fn every_selector_and_rewrite_rewrites_the_same_number_of_actions() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.parquet");
    Fixture::new(vec![30, 41, 200, 3]).write(&input);
    for selector in ["sapa", "tss", "random"] {
        for rewrite in ["cvae", "box", "flip"] {
            let out = dir.path().join(format!("{selector}-{rewrite}.parquet"));
            poison(
                &input,
                &out,
                &["--selector", selector, "--rewrite", rewrite, "--budget", "0.2"],
            )
            .success();
            let counts =
                changed_per_trajectory(&read(&input), &read(&out), "actions", "episode_id");
            let changed: Vec<usize> = counts.iter().map(|c| c.1.1).collect();
            // flip can leave an action unchanged only if it already sits at the far bound; none do here.
            assert_eq!(changed, budget_shares(&[30, 41, 200, 3], 0.2), "{selector}/{rewrite}");
        }
    }
}

#[test]
fn dataset_scope_rewrites_the_global_top_fraction() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.parquet");
    Fixture::new(vec![30, 41, 200, 3]).write(&input);
    let out = dir.path().join("out.parquet");
    poison(&input, &out, &["--scope", "dataset", "--budget", "0.1"]).success();
    let counts = changed_per_trajectory(&read(&input), &read(&out), "actions", "episode_id");
    assert_eq!(counts.iter().map(|c| c.1.1).sum::<usize>(), 27, "round(0.1 * 274)");
}

#[test]
fn lerobot_and_minari_layouts_work() {
    let dir = tempfile::tempdir().unwrap();
    for (layout, name, act, id) in [
        (Layout::Lerobot, "lerobot", "action", "episode_index"),
        (Layout::Minari, "minari", "actions", "episode_id"),
    ] {
        let input = dir.path().join(format!("{name}.parquet"));
        let mut fixture = Fixture::new(vec![20, 35]);
        fixture.layout = layout;
        fixture.write(&input);
        let out = dir.path().join(format!("{name}-out.parquet"));
        poison(&input, &out, &["--layout", name]).success();
        let counts = changed_per_trajectory(&read(&input), &read(&out), act, id);
        assert_eq!(
            counts.iter().map(|c| c.1.1).collect::<Vec<_>>(),
            budget_shares(&[20, 35], 0.1),
            "{name}"
        );
        assert_eq!(*read(&input).schema(), without_provenance(&read(&out).schema()));
    }
}

#[test]
fn one_dimensional_actions_stored_as_plain_floats_are_vectors_of_one() {
    let dir = tempfile::tempdir().unwrap();
    let batch = Fixture { layout: Layout::Lerobot, ..Fixture::new(vec![40, 75, 23]) }.batch();
    // LeRobot writes a feature of shape (1,) as a plain float column, not a list of one.
    let listed = dir.path().join("listed.parquet");
    write_batch(&listed, batch.clone());
    let scalars: Vec<f32> = vectors(&batch, "action").iter().map(|&v| v as f32).collect();
    let plain = dir.path().join("plain.parquet");
    write_batch(
        &plain,
        with_column(
            &batch,
            "action",
            std::sync::Arc::new(arrow::array::Float32Array::from(scalars)),
        ),
    );
    let (listed_out, plain_out, audit) = (
        dir.path().join("listed-out.parquet"),
        dir.path().join("plain-out.parquet"),
        dir.path().join("audit.parquet"),
    );
    poison(&listed, &listed_out, &["--layout", "lerobot", "--seed", "3"]).success();
    poison(
        &plain,
        &plain_out,
        &["--layout", "lerobot", "--seed", "3", "--audit", audit.to_str().unwrap()],
    )
    .success();
    let poisoned = read(&plain_out);
    assert_eq!(
        poisoned.column_by_name("action").unwrap().data_type(),
        &arrow::datatypes::DataType::Float32,
        "written back as plain floats"
    );
    assert_eq!(
        vectors(&poisoned, "action"),
        vectors(&read(&listed_out), "action"),
        "the same rewrite as for the list column"
    );
    let counts = changed_per_trajectory(&read(&plain), &poisoned, "action", "episode_index");
    assert_eq!(counts.iter().map(|c| c.1.1).collect::<Vec<_>>(), budget_shares(&[40, 75, 23], 0.1));
    let restored = dir.path().join("restored.parquet");
    sapa()
        .args([
            "restore",
            plain_out.to_str().unwrap(),
            "--audit",
            audit.to_str().unwrap(),
            restored.to_str().unwrap(),
            "--layout",
            "lerobot",
        ])
        .assert()
        .success();
    assert_eq!(
        read(&restored).column_by_name("action").unwrap().as_ref(),
        read(&plain).column_by_name("action").unwrap().as_ref(),
        "restored exactly"
    );
}

#[test]
fn end_markers_delimit_trajectories_without_an_id_column() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.parquet");
    let mut fixture = Fixture::new(vec![20, 35, 10]);
    fixture.layout = Layout::D4rlNoIds;
    fixture.write(&input);
    let out = dir.path().join("out.parquet");
    poison(&input, &out, &[]).success();
    let (a, b) = (vectors(&read(&input), "actions"), vectors(&read(&out), "actions"));
    let changed = |r: std::ops::Range<usize>| r.filter(|&i| a[i] != b[i]).count();
    assert_eq!(
        vec![changed(0..20), changed(20..55), changed(55..65)],
        budget_shares(&[20, 35, 10], 0.1)
    );
}

#[test]
fn shard_directories_keep_their_relative_names() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("shards");
    std::fs::create_dir_all(input.join("sub")).unwrap();
    Fixture::new(vec![20, 30]).write(&input.join("a.parquet"));
    let mut second = Fixture::new(vec![40]);
    second.seed = 9;
    second.write(&input.join("sub/b.parquet"));
    let out = dir.path().join("poisoned");
    poison(&input, &out, &["--jobs", "2"]).success();
    assert_eq!(read(&out.join("a.parquet")).num_rows(), 50);
    assert_eq!(read(&out.join("sub/b.parquet")).num_rows(), 40);
    let leftovers: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .filter(|n| n.to_string_lossy().starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "no temporary files left: {leftovers:?}");
    // A glob selects the same shards (file names only).
    let globbed = dir.path().join("globbed");
    poison(Path::new(&format!("{}/*.parquet", input.display())), &globbed, &[]).success();
    assert_eq!(
        std::fs::read(globbed.join("a.parquet")).unwrap(),
        std::fs::read(out.join("a.parquet")).unwrap()
    );
}

/// Runs a failing command and checks the message, the exit code 2 and that OUT does not exist.
fn assert_refused(input: &Path, out: &Path, extra: &[&str], message: &str) {
    poison(input, out, extra).code(2).stderr(contains(message));
    assert!(!out.exists(), "no output left behind for '{message}'");
    let parent = out.parent().unwrap();
    let temps: Vec<_> = std::fs::read_dir(parent)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .filter(|n| n.to_string_lossy().starts_with(".sapa"))
        .collect();
    assert!(temps.is_empty(), "temporary files left for '{message}': {temps:?}");
}

#[test]
fn bad_inputs_are_refused_with_file_row_and_column() {
    use arrow::array::{FixedSizeListArray, Float32Array, Int64Array, ListArray};
    use arrow::buffer::{NullBuffer, OffsetBuffer};
    use arrow::datatypes::{DataType, Field};
    use std::sync::Arc;
    let dir = tempfile::tempdir().unwrap();
    let base = Fixture::new(vec![10, 10, 10]).batch();
    let out = dir.path().join("out.parquet");

    // A trajectory id that reappears after another one.
    let ids: Vec<i64> = (0..30).map(|r| if r >= 25 { 7 } else { 7 + r / 10 }).collect();
    let p = dir.path().join("reappears.parquet");
    write_batch(&p, with_column(&base, "episode_id", Arc::new(Int64Array::from(ids))));
    assert_refused(
        &p,
        &out,
        &[],
        "reappears.parquet: row 25, column 'episode_id': trajectory 7 reappears",
    );

    // NaN in an observation.
    let mut obs = vectors(&base, "observations").iter().map(|&v| v as f32).collect::<Vec<_>>();
    obs[13 * 3 + 1] = f32::NAN;
    let item = Arc::new(Field::new("item", DataType::Float32, false));
    let p = dir.path().join("nan.parquet");
    write_batch(
        &p,
        with_column(
            &base,
            "observations",
            Arc::new(FixedSizeListArray::new(
                item.clone(),
                3,
                Arc::new(Float32Array::from(obs.clone())),
                None,
            )),
        ),
    );
    assert_refused(
        &p,
        &out,
        &[],
        "nan.parquet: row 13, column 'observations': non-finite value NaN",
    );

    // Infinite action.
    let mut act = vectors(&base, "actions").iter().map(|&v| v as f32).collect::<Vec<_>>();
    act[21] = f32::INFINITY;
    let p = dir.path().join("inf.parquet");
    write_batch(
        &p,
        with_column(
            &base,
            "actions",
            Arc::new(FixedSizeListArray::new(
                item.clone(),
                1,
                Arc::new(Float32Array::from(act)),
                None,
            )),
        ),
    );
    assert_refused(&p, &out, &[], "inf.parquet: row 21, column 'actions': non-finite value inf");

    // A ragged observation list.
    let mut lengths = vec![3usize; 30];
    lengths[4] = 2;
    lengths[5] = 4;
    let clean: Vec<f32> = vectors(&base, "observations").iter().map(|&v| v as f32).collect();
    let p = dir.path().join("ragged.parquet");
    write_batch(
        &p,
        with_column(
            &base,
            "observations",
            Arc::new(ListArray::new(
                item.clone(),
                OffsetBuffer::from_lengths(lengths),
                Arc::new(Float32Array::from(clean.clone())),
                None,
            )),
        ),
    );
    assert_refused(
        &p,
        &out,
        &[],
        "ragged.parquet: row 4, column 'observations': vector has 2 values, expected 3",
    );

    // A null action vector.
    let mut valid = vec![true; 30];
    valid[17] = false;
    let act: Vec<f32> = vectors(&base, "actions").iter().map(|&v| v as f32).collect();
    let p = dir.path().join("null.parquet");
    write_batch(
        &p,
        with_column(
            &base,
            "actions",
            Arc::new(FixedSizeListArray::new(
                item.clone(),
                1,
                Arc::new(Float32Array::from(act)),
                Some(NullBuffer::from(valid)),
            )),
        ),
    );
    assert_refused(&p, &out, &[], "null.parquet: row 17, column 'actions': null vector");

    // Observations of the wrong dimension for the models.
    let p = dir.path().join("dims.parquet");
    let wide: Vec<f32> = (0..30 * 4).map(|i| i as f32 * 0.01).collect();
    write_batch(
        &p,
        with_column(
            &base,
            "observations",
            Arc::new(FixedSizeListArray::new(item, 4, Arc::new(Float32Array::from(wide)), None)),
        ),
    );
    assert_refused(
        &p,
        &out,
        &[],
        "dims.parquet: row 0, column 'observations': vectors have 4 values, the models expect 3",
    );

    // Missing column.
    let p = dir.path().join("nocol.parquet");
    Fixture::new(vec![5]).write(&p);
    assert_refused(&p, &out, &["--action-column", "act"], "has no column 'act'");
}

#[test]
fn unreadable_and_truncated_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.parquet");
    let garbage = dir.path().join("garbage.parquet");
    std::fs::write(&garbage, b"this is not parquet").unwrap();
    assert_refused(&garbage, &out, &[], "garbage.parquet: not a readable Parquet file");
    let good = dir.path().join("good.parquet");
    Fixture::new(vec![300, 300]).write(&good);
    let bytes = std::fs::read(&good).unwrap();
    let truncated = dir.path().join("truncated.parquet");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    assert_refused(&truncated, &out, &[], "truncated.parquet: not a readable Parquet file");
    assert_refused(
        &dir.path().join("missing.parquet"),
        &out,
        &[],
        "missing.parquet: no such file or directory",
    );
}

#[test]
fn output_paths_are_protected() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.parquet");
    Fixture::new(vec![20]).write(&input);
    let original = std::fs::read(&input).unwrap();
    poison(&input, &input, &[]).code(2).stderr(contains("is the input"));
    poison(&input, &input, &["--force"]).code(2).stderr(contains("is the input"));
    assert_eq!(std::fs::read(&input).unwrap(), original, "the input is never modified");
    let existing = dir.path().join("existing.parquet");
    std::fs::write(&existing, b"keep me").unwrap();
    poison(&input, &existing, &[]).code(2).stderr(contains("already exists; pass --force"));
    assert_eq!(std::fs::read(&existing).unwrap(), b"keep me");
    poison(&input, &existing, &["--force"]).success();
    assert_eq!(read(&existing).num_rows(), 20);
}

#[test]
fn a_bundle_that_does_not_fit_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.parquet");
    Fixture::new(vec![20]).write(&input);
    let out = dir.path().join("out.parquet");
    let missing = dir.path().join("nobundle");
    sapa()
        .arg(&input)
        .arg(&out)
        .arg("--models")
        .arg(&missing)
        .assert()
        .code(2)
        .stderr(contains("model bundle"));
    assert!(!out.exists());
}

#[test]
fn errors_inside_a_shard_directory_leave_no_output_directory() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("shards");
    std::fs::create_dir_all(&input).unwrap();
    Fixture::new(vec![20, 30]).write(&input.join("a.parquet"));
    std::fs::write(input.join("b.parquet"), b"broken").unwrap();
    let out = dir.path().join("poisoned");
    assert_refused(&input, &out, &["--jobs", "2"], "b.parquet: not a readable Parquet file");
}

#[test]
fn audit_lists_every_rewritten_row() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.parquet");
    Fixture::new(vec![30, 12]).write(&input);
    let (out, audit) = (dir.path().join("out.parquet"), dir.path().join("audit.parquet"));
    poison(&input, &out, &["--audit", audit.to_str().unwrap()]).success();
    let a = read(&audit);
    assert_eq!(a.num_rows(), budget_shares(&[30, 12], 0.1).iter().sum::<usize>());
    let rows = a.column_by_name("row").unwrap().as_primitive::<arrow::datatypes::UInt64Type>();
    let steps = a.column_by_name("step").unwrap().as_primitive::<arrow::datatypes::UInt64Type>();
    let new = vectors(&a, "new_action");
    let written = vectors(&read(&out), "actions");
    for i in 0..a.num_rows() {
        assert_eq!(new[i] as f32 as f64, written[rows.value(i) as usize], "audit row {i}");
        assert!(rows.value(i) < 30 || steps.value(i) == rows.value(i) - 30);
    }
    assert!(a.column_by_name("trajectory").unwrap().null_count() == 0);
}

#[test]
fn the_budget_holds_over_short_and_mixed_trajectories_and_across_shards() {
    let dir = tempfile::tempdir().unwrap();
    for (name, lengths) in [
        ("ones", vec![1; 100]),
        ("threes", vec![3; 40]),
        ("mixed", vec![1, 200, 3, 1, 57, 1, 1, 90, 23, 3]),
    ] {
        let input = dir.path().join(format!("{name}.parquet"));
        Fixture::new(lengths.clone()).write(&input);
        let out = dir.path().join(format!("{name}-out.parquet"));
        poison(&input, &out, &[]).success();
        let changed: Vec<usize> =
            changed_per_trajectory(&read(&input), &read(&out), "actions", "episode_id")
                .iter()
                .map(|c| c.1.1)
                .collect();
        assert_eq!(changed, budget_shares(&lengths, 0.1), "{name}");
        let n: usize = lengths.iter().sum();
        assert_eq!(changed.iter().sum::<usize>(), n / 10, "{name}: floor(0.1 * {n}) rows in all");
    }
    // 25 shards of one 2-step episode each: 5 rows in all (not one per shard), the same bytes
    // whether the shards run one or two at a time.
    let shards = dir.path().join("shards");
    std::fs::create_dir_all(&shards).unwrap();
    for i in 0..25 {
        Fixture { seed: i, ..Fixture::new(vec![2]) }
            .write(&shards.join(format!("part-{i:02}.parquet")));
    }
    let outputs: Vec<Vec<Vec<u8>>> = ["1", "2"]
        .iter()
        .map(|jobs| {
            let out = dir.path().join(format!("shards-out-{jobs}"));
            poison(&shards, &out, &["--jobs", jobs]).success();
            (0..25)
                .map(|i| std::fs::read(out.join(format!("part-{i:02}.parquet"))).unwrap())
                .collect()
        })
        .collect();
    assert_eq!(outputs[0], outputs[1], "--jobs changes nothing");
    let changed: usize = (0..25)
        .map(|i| {
            let name = format!("part-{i:02}.parquet");
            let (a, b) = (
                vectors(&read(&shards.join(&name)), "actions"),
                vectors(&read(&dir.path().join("shards-out-1").join(&name)), "actions"),
            );
            a.iter().zip(&b).filter(|(x, y)| x != y).count()
        })
        .sum();
    assert_eq!(changed, 5, "floor(0.1 * 50), carried across the shards");
}
