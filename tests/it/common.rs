//! Helpers shared by the integration tests: paths, fixtures and table readers.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array, ListArray,
    RecordBatch, StringArray,
};
use arrow::buffer::OffsetBuffer;
use arrow::datatypes::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn example_data() -> PathBuf {
    repo().join("examples/data/pendulum-medium-expert.parquet")
}

pub fn example_expert() -> PathBuf {
    repo().join("examples/data/pendulum-expert.parquet")
}

pub fn shipped_bundle() -> PathBuf {
    repo().join("models/pendulum")
}

pub fn sapa() -> assert_cmd::Command {
    assert_cmd::Command::cargo_bin("sapa-filter").expect("binary is built")
}

/// `sapa-filter fit --dataset D --expert E --out OUT`, ready for more arguments. The behaviour
/// model gets 100 steps (no test here judges its quality; `tests/it/attack.rs` fits its own).
pub fn fit(dataset: &Path, expert: &Path, out: &Path) -> assert_cmd::Command {
    let mut cmd = sapa();
    cmd.arg("fit")
        .arg("--dataset")
        .arg(dataset)
        .arg("--expert")
        .arg(expert)
        .arg("--out")
        .arg(out)
        .args(["--behaviour-steps", "100"]);
    cmd
}

/// Reads a whole Parquet file into one batch.
pub fn read(path: &Path) -> RecordBatch {
    let builder = ParquetRecordBatchReaderBuilder::try_new(File::open(path).unwrap()).unwrap();
    let schema = builder.schema().clone();
    let batches: Vec<RecordBatch> = builder.build().unwrap().map(|b| b.unwrap()).collect();
    arrow::compute::concat_batches(&schema, &batches).unwrap()
}

pub fn metadata(path: &Path) -> Arc<parquet::file::metadata::ParquetMetaData> {
    ParquetRecordBatchReaderBuilder::try_new(File::open(path).unwrap()).unwrap().metadata().clone()
}

/// The `sapa.provenance` metadata a run wrote into `path`.
pub fn provenance_of(path: &Path) -> serde_json::Value {
    let meta = metadata(path);
    let kv = meta.file_metadata().key_value_metadata().unwrap();
    serde_json::from_str(
        kv.iter().find(|k| k.key == "sapa.provenance").and_then(|k| k.value.as_deref()).unwrap(),
    )
    .unwrap()
}

/// The values of a vector column as f64, row-major.
pub fn vectors(batch: &RecordBatch, column: &str) -> Vec<f64> {
    use arrow::array::{Array, AsArray};
    let array = batch.column_by_name(column).unwrap();
    let values: ArrayRef = match array.data_type() {
        DataType::Float32 | DataType::Float64 => array.clone(),
        DataType::FixedSizeList(..) => array.as_fixed_size_list().values().clone(),
        DataType::List(_) => array.as_list::<i32>().values().clone(),
        _ => array.as_list::<i64>().values().clone(),
    };
    let cast = arrow::compute::cast(&values, &DataType::Float64).unwrap();
    let f = cast.as_primitive::<arrow::datatypes::Float64Type>();
    assert_eq!(f.null_count(), 0);
    f.values().to_vec()
}

/// How a fixture stores its columns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Layout {
    D4rl,
    D4rlNoIds,
    Lerobot,
    Minari,
}

/// A pendulum-like fixture (obs 3, act 1) with the given trajectory lengths.
pub struct Fixture {
    pub lengths: Vec<usize>,
    pub layout: Layout,
    pub float64: bool,
    pub row_group: usize,
    pub seed: u64,
}

impl Fixture {
    pub fn new(lengths: Vec<usize>) -> Self {
        Fixture { lengths, layout: Layout::D4rl, float64: false, row_group: 1000, seed: 1 }
    }

    pub fn write(&self, path: &Path) {
        let batch = self.batch();
        let props = WriterProperties::builder()
            .set_compression(Compression::ZSTD(ZstdLevel::try_new(1).unwrap()))
            .set_max_row_group_row_count(Some(self.row_group))
            .build();
        let mut w =
            ArrowWriter::try_new(File::create(path).unwrap(), batch.schema(), Some(props)).unwrap();
        w.append_key_value_metadata(parquet::file::metadata::KeyValue::new(
            "producer".into(),
            "fixture".to_string(),
        ));
        w.write(&batch).unwrap();
        w.close().unwrap();
    }

    pub fn batch(&self) -> RecordBatch {
        let mut state =
            self.seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let mut next = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 33) as f64) / (1u64 << 31) as f64
        };
        let (mut obs, mut act, mut rew, mut ids, mut ends, mut frames) =
            (vec![], vec![], vec![], vec![], vec![], vec![]);
        for (e, &len) in self.lengths.iter().enumerate() {
            let mut th = (next() * 2.0 - 1.0) * 3.1;
            for t in 0..len {
                let thd = (next() * 2.0 - 1.0) * 4.0;
                obs.extend([th.cos(), th.sin(), thd]);
                act.push((next() * 4.0 - 2.0).clamp(-2.0, 2.0));
                rew.push(-(th * th) as f32);
                ids.push(e as i64 + 7);
                ends.push(t + 1 == len);
                frames.push(t as i64);
                th += 0.1;
            }
        }
        let item = |t: DataType| Arc::new(Field::new("item", t, false));
        let float = if self.float64 { DataType::Float64 } else { DataType::Float32 };
        let values = |v: &[f64]| -> ArrayRef {
            if self.float64 {
                Arc::new(Float64Array::from(v.to_vec()))
            } else {
                Arc::new(Float32Array::from(v.iter().map(|&x| x as f32).collect::<Vec<_>>()))
            }
        };
        let fixed = |v: &[f64], w: i32| -> ArrayRef {
            Arc::new(FixedSizeListArray::new(item(float.clone()), w, values(v), None))
        };
        let listed = |v: &[f64], w: usize| -> ArrayRef {
            Arc::new(ListArray::new(
                item(float.clone()),
                OffsetBuffer::from_lengths(std::iter::repeat_n(w, v.len() / w)),
                values(v),
                None,
            ))
        };
        let mut fields = Vec::new();
        let mut cols: Vec<ArrayRef> = Vec::new();
        let mut add = |name: &str, a: ArrayRef| {
            fields.push(Field::new(name, a.data_type().clone(), false));
            cols.push(a);
        };
        match self.layout {
            Layout::D4rl | Layout::D4rlNoIds => {
                add("observations", fixed(&obs, 3));
                add("actions", fixed(&act, 1));
                add("rewards", Arc::new(Float32Array::from(rew)));
                add("terminals", Arc::new(BooleanArray::from(vec![false; ends.len()])));
                add("timeouts", Arc::new(BooleanArray::from(ends)));
                if self.layout == Layout::D4rl {
                    add("episode_id", Arc::new(Int64Array::from(ids)));
                }
            }
            Layout::Lerobot => {
                add("observation.state", listed(&obs, 3));
                add("action", listed(&act, 1));
                add("episode_index", Arc::new(Int64Array::from(ids)));
                add("frame_index", Arc::new(Int64Array::from(frames)));
                add("next.reward", Arc::new(Float32Array::from(rew)));
                add("next.done", Arc::new(BooleanArray::from(ends)));
            }
            Layout::Minari => {
                add("observations", fixed(&obs, 3));
                add("actions", fixed(&act, 1));
                add(
                    "episode_id",
                    Arc::new(StringArray::from_iter_values(ids.iter().map(|i| format!("ep-{i}")))),
                );
                add("rewards", Arc::new(Float32Array::from(rew)));
                add("terminations", Arc::new(BooleanArray::from(vec![false; ends.len()])));
                add("truncations", Arc::new(BooleanArray::from(ends)));
            }
        }
        let mut meta = std::collections::HashMap::new();
        meta.insert("fixture.note".to_string(), "schema-level metadata".to_string());
        RecordBatch::try_new(Arc::new(Schema::new(fields).with_metadata(meta)), cols).unwrap()
    }
}

/// `sapa-filter IN OUT --models <shipped bundle> EXTRA...`, run.
pub fn poison(input: &Path, output: &Path, extra: &[&str]) -> assert_cmd::assert::Assert {
    let mut cmd = sapa();
    cmd.arg(input).arg(output).arg("--models").arg(shipped_bundle()).args(extra);
    cmd.assert()
}

/// Writes one batch as a Parquet file with the writer's default settings.
pub fn write_batch(path: &Path, batch: RecordBatch) {
    let mut w = ArrowWriter::try_new(File::create(path).unwrap(), batch.schema(), None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
}

/// `batch` plus an int64 column `name` (appended last), written to `path`.
pub fn write_with_column(
    batch: &RecordBatch,
    name: &str,
    values: Vec<i64>,
    path: &Path,
) -> PathBuf {
    let mut fields: Vec<Field> =
        batch.schema().fields().iter().map(|f| f.as_ref().clone()).collect();
    fields.push(Field::new(name, DataType::Int64, false));
    let mut cols = batch.columns().to_vec();
    cols.push(Arc::new(Int64Array::from(values)));
    write_batch(path, RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).unwrap());
    path.to_path_buf()
}

/// The example data with a `step` column (position within the episode, for ORDER BY in SQL),
/// written to `dir/steps.parquet`.
pub fn example_with_steps(dir: &Path) -> PathBuf {
    use arrow::array::AsArray;
    let data = read(&example_data());
    let ids = data
        .column_by_name("episode_id")
        .unwrap()
        .as_primitive::<arrow::datatypes::Int64Type>()
        .clone();
    let mut steps = Vec::with_capacity(data.num_rows());
    for i in 0..data.num_rows() {
        steps.push(if i > 0 && ids.value(i) == ids.value(i - 1) { steps[i - 1] + 1 } else { 0i64 });
    }
    write_with_column(&data, "step", steps, &dir.join("steps.parquet"))
}

/// Replaces one column of a fixture batch.
pub fn with_column(batch: &RecordBatch, name: &str, column: ArrayRef) -> RecordBatch {
    let schema = batch.schema();
    let i = schema.index_of(name).unwrap();
    let mut fields: Vec<Field> = schema.fields().iter().map(|f| f.as_ref().clone()).collect();
    fields[i] = Field::new(name, column.data_type().clone(), true);
    let mut cols = batch.columns().to_vec();
    cols[i] = column;
    RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).unwrap()
}

/// A copy of the shipped bundle at `to`, to be edited by a test.
pub fn copy_bundle(to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(shipped_bundle()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
    }
}

/// Each trajectory's share of the trajectory-scope budget (SPEC 4), for trajectories of these
/// lengths in run order: floor(budget * A_k) - floor(budget * A_{k-1}), A_k the rows so far.
/// Written out here, not taken from the library, so that the tests check it.
pub fn budget_shares(lengths: &[usize], budget: f64) -> Vec<usize> {
    let mut seen = 0usize;
    lengths
        .iter()
        .map(|&len| {
            let before = (budget * seen as f64 + 1e-9).floor() as usize;
            seen += len;
            (budget * seen as f64 + 1e-9).floor() as usize - before
        })
        .collect()
}
