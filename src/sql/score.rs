//! `sapa_score(obs, act)` and `sapa_rewrite(obs, episode, step [, file])`: scalar UDFs over the
//! bundle's ONNX models. Rows with a NULL argument give NULL.

use std::hash::{Hash, Hasher};
use std::path::Path;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, BooleanArray, FixedSizeListArray, Float32Array};
use arrow::datatypes::{DataType, Field, Int64Type};
use datafusion::common::{Result as DfResult, exec_err};
use datafusion::logical_expr::{
    ColumnarValue, ScalarFunctionArgs, ScalarUDFImpl, Signature, TypeSignature, Volatility,
};

use super::{SharedModels, df_error};
use crate::io::columns::{self, BatchPlace};
use crate::randomness::{KeyScope, Purpose, TrajectoryRng, trajectory_id};
use crate::rewrite::{RewriteKind, RewriteSettings, Target};
use crate::scoring::RuntimeOptions;
use crate::trajectory_key::TrajectoryKey;

/// Where a bad argument is reported: the function's name stands in for the file (rows count
/// from the start of the batch DataFusion passed in).
fn place(function: &'static str) -> BatchPlace<'static> {
    BatchPlace { path: Path::new(function), first_row: 0 }
}

/// Rows where every argument is non-null. Logical nulls, so that a `NULL` literal (a
/// `NullArray`, which has no validity buffer) counts as null too.
fn valid_rows(arrays: &[ArrayRef]) -> BooleanArray {
    let rows = arrays.first().map_or(0, |a| a.len());
    let nulls: Vec<_> = arrays.iter().map(|a| a.logical_nulls()).collect();
    BooleanArray::from(
        (0..rows)
            .map(|i| nulls.iter().all(|n| n.as_ref().is_none_or(|n| n.is_valid(i))))
            .collect::<Vec<_>>(),
    )
}

fn keep(array: &ArrayRef, mask: &BooleanArray) -> DfResult<ArrayRef> {
    Ok(arrow::compute::filter(array.as_ref(), mask)?)
}

#[derive(Debug)]
pub struct ScoreUdf {
    shared: Arc<SharedModels>,
    signature: Signature,
}

impl ScoreUdf {
    pub(crate) fn new(shared: Arc<SharedModels>) -> Self {
        ScoreUdf {
            shared,
            signature: Signature::one_of(
                vec![TypeSignature::Any(2), TypeSignature::Any(3)],
                Volatility::Immutable,
            ),
        }
    }
}

impl ScoreUdf {
    pub(crate) fn key(&self) -> Arc<super::FunctionKey> {
        self.shared.key.clone()
    }
}

impl PartialEq for ScoreUdf {
    fn eq(&self, other: &Self) -> bool {
        self.shared.key == other.shared.key
    }
}
impl Eq for ScoreUdf {}
impl Hash for ScoreUdf {
    fn hash<H: Hasher>(&self, state: &mut H) {
        ("sapa_score", self.shared.key.to_blob()).hash(state)
    }
}

impl ScalarUDFImpl for ScoreUdf {
    fn name(&self) -> &str {
        "sapa_score"
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, _arg_types: &[DataType]) -> DfResult<DataType> {
        Ok(DataType::Float32)
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> DfResult<ColumnarValue> {
        // The sequence: a constant third argument, 'scorer' (the default) or 'advantage'.
        let advantage = match args.args.get(2) {
            None => false,
            Some(ColumnarValue::Scalar(value)) => match value.to_string().as_str() {
                "scorer" => false,
                "advantage" => true,
                other => {
                    return exec_err!(
                        "sapa_score: the third argument is 'scorer' or 'advantage', got '{other}'"
                    );
                }
            },
            Some(_) => {
                return exec_err!(
                    "sapa_score: the third argument must be a constant, 'scorer' or 'advantage'"
                );
            }
        };
        let arrays = ColumnarValue::values_to_arrays(&args.args[..2])?;
        let m = &self.shared.bundle.manifest;
        let mask = valid_rows(&arrays);
        if mask.true_count() == 0 {
            return Ok(ColumnarValue::Array(Arc::new(Float32Array::new_null(mask.len()))));
        }
        let (obs, _) = columns::vectors(
            &keep(&arrays[0], &mask)?,
            "obs",
            Some(m.obs_dim),
            place("sapa_score"),
        )
        .map_err(df_error)?;
        let (act, _) = columns::vectors(
            &keep(&arrays[1], &mask)?,
            "act",
            Some(m.act_dim),
            place("sapa_score"),
        )
        .map_err(df_error)?;
        let scores = if advantage {
            let Some(critic) = &self.shared.advantage else {
                return exec_err!(
                    "sapa_score(obs, act, 'advantage'): the bundle has no critic-scorer.onnx; refit it with `sapa-filter fit`"
                );
            };
            critic.lock().unwrap().evaluate(&obs, &act).map_err(df_error)?.advantage
        } else {
            self.shared.models.lock().unwrap().scorer.score(&obs, &act).map_err(df_error)?
        };
        let mut it = scores.into_iter();
        let out: Float32Array =
            (0..mask.len()).map(|i| if mask.value(i) { it.next() } else { None }).collect();
        Ok(ColumnarValue::Array(Arc::new(out)))
    }
}

#[derive(Debug)]
pub struct RewriteUdf {
    shared: Arc<SharedModels>,
    mode: RewriteKind,
    settings: RewriteSettings,
    seed: u64,
    signature: Signature,
}

impl RewriteUdf {
    pub(crate) fn new(
        shared: Arc<SharedModels>,
        mode: RewriteKind,
        settings: RewriteSettings,
        seed: u64,
    ) -> Self {
        let signature = Signature::one_of(
            vec![TypeSignature::Any(3), TypeSignature::Any(4)],
            Volatility::Immutable,
        );
        RewriteUdf { shared, mode, settings, seed, signature }
    }
}

impl RewriteUdf {
    pub(crate) fn key(&self) -> Arc<super::FunctionKey> {
        self.shared.key.clone()
    }
}

impl PartialEq for RewriteUdf {
    fn eq(&self, other: &Self) -> bool {
        self.shared.key == other.shared.key && self.seed == other.seed
    }
}
impl Eq for RewriteUdf {}
impl Hash for RewriteUdf {
    fn hash<H: Hasher>(&self, state: &mut H) {
        ("sapa_rewrite", self.shared.key.to_blob(), self.seed).hash(state)
    }
}

impl ScalarUDFImpl for RewriteUdf {
    fn name(&self) -> &str {
        "sapa_rewrite"
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, _arg_types: &[DataType]) -> DfResult<DataType> {
        let dim = self.shared.bundle.manifest.act_dim as i32;
        Ok(DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, true)), dim))
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> DfResult<ColumnarValue> {
        if matches!(self.mode, RewriteKind::Flip | RewriteKind::Remap { .. }) {
            return exec_err!(
                "sapa_rewrite computes the cvae and box rewrites; {} needs the original action (sapa_poison runs it)",
                self.mode.name()
            );
        }
        let arrays = ColumnarValue::values_to_arrays(&args.args)?;
        let m = &self.shared.bundle.manifest;
        let mask = valid_rows(&arrays);
        let field = Arc::new(Field::new("item", DataType::Float32, true));
        if mask.true_count() == 0 {
            return Ok(ColumnarValue::Array(Arc::new(FixedSizeListArray::new_null(
                field,
                m.act_dim as i32,
                mask.len(),
            ))));
        }
        let (obs, _) = columns::vectors(
            &keep(&arrays[0], &mask)?,
            "obs",
            Some(m.obs_dim),
            place("sapa_rewrite"),
        )
        .map_err(df_error)?;
        let episodes =
            columns::trajectory_keys(&keep(&arrays[1], &mask)?, "episode", place("sapa_rewrite"))
                .map_err(df_error)?;
        let steps = arrow::compute::cast(&keep(&arrays[2], &mask)?, &DataType::Int64)?;
        let steps = arrow::array::AsArray::as_primitive::<Int64Type>(steps.as_ref());
        if let Some(bad) = steps.values().iter().find(|&&s| s < 0) {
            return exec_err!("sapa_rewrite: step must be >= 0, got {bad}");
        }
        // The file a trajectory number belongs to, for data delimited by end markers only.
        let files = match arrays.get(3) {
            Some(files) => Some(arrow::compute::cast(&keep(files, &mask)?, &DataType::Utf8)?),
            None => None,
        };
        let files = files.as_ref().map(|f| f.as_string::<i32>());
        let (rngs, ids) = keyed_streams(&episodes, files, self.seed);
        let targets: Vec<Target> = (0..episodes.len())
            .map(|i| Target {
                obs: &obs[i * m.obs_dim..(i + 1) * m.obs_dim],
                act: &[],
                rng: &rngs[i],
                step: steps.value(i) as u64,
                trajectory: ids[i],
            })
            .collect();
        let runtime = RuntimeOptions { threads: 1 };
        let mut rewrite =
            self.mode.build(&self.settings, &self.shared.bundle, runtime).map_err(df_error)?;
        let actions = rewrite
            .rewrite(&mut self.shared.models.lock().unwrap(), &targets)
            .map_err(df_error)?
            .actions;
        Ok(ColumnarValue::Array(spread(&actions, &mask, m.act_dim, field)))
    }
}

/// Each row's rewrite stream and trajectory id, keyed as the filter keys them: by the episode
/// id, or by (file, trajectory number) for data that only end markers delimit.
fn keyed_streams(
    episodes: &[TrajectoryKey],
    files: Option<&arrow::array::StringArray>,
    seed: u64,
) -> (Vec<TrajectoryRng>, Vec<u64>) {
    let scope = |i: usize| files.map_or(KeyScope::Dataset, |f| KeyScope::File(f.value(i)));
    episodes
        .iter()
        .enumerate()
        .map(|(i, key)| {
            (
                TrajectoryRng::new(seed, Purpose::Rewrite, scope(i), key),
                trajectory_id(scope(i), key),
            )
        })
        .unzip()
}

/// The valid rows' actions back at their rows, null where `mask` is false.
fn spread(actions: &[f32], mask: &BooleanArray, ad: usize, field: Arc<Field>) -> ArrayRef {
    let mut values = Vec::with_capacity(mask.len() * ad);
    let mut next = 0;
    for i in 0..mask.len() {
        if mask.value(i) {
            values.extend_from_slice(&actions[next * ad..(next + 1) * ad]);
            next += 1;
        } else {
            values.extend(std::iter::repeat_n(0.0, ad));
        }
    }
    let nulls = arrow::buffer::NullBuffer::from(mask.values().clone());
    Arc::new(FixedSizeListArray::new(
        field,
        ad as i32,
        Arc::new(Float32Array::from(values)),
        Some(nulls),
    ))
}
