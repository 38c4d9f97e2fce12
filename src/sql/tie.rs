//! `sapa_tie(episode, step [, file])`: the filter's keyed tie-break of a step (see
//! [`crate::selection::tie_key`]), so that a plain-SQL attack can order equal ranks as the CLI does:
//! `ORDER BY phi DESC, sapa_tie(episode_id, step) DESC`.

use std::hash::{Hash, Hasher};
use std::path::Path;
use std::sync::Arc;

use arrow::array::{Array, AsArray, UInt64Array};
use arrow::datatypes::{DataType, Int64Type};
use datafusion::common::{Result as DfResult, exec_err};
use datafusion::logical_expr::{
    ColumnarValue, ScalarFunctionArgs, ScalarUDFImpl, Signature, TypeSignature, Volatility,
};

use super::df_error;
use crate::io::columns::{self, BatchPlace};
use crate::randomness::{KeyScope, Purpose, TrajectoryRng};

#[derive(Debug, PartialEq)]
pub struct TieUdf {
    seed: u64,
    /// The session's functions this one belongs to (what a cluster ships it by).
    key: Arc<super::FunctionKey>,
    signature: Signature,
}
impl Eq for TieUdf {}

impl TieUdf {
    pub(crate) fn new(seed: u64, key: Arc<super::FunctionKey>) -> Self {
        TieUdf {
            seed,
            key,
            signature: Signature::one_of(
                vec![TypeSignature::Any(2), TypeSignature::Any(3)],
                Volatility::Immutable,
            ),
        }
    }

    pub(crate) fn key(&self) -> Arc<super::FunctionKey> {
        self.key.clone()
    }
}

impl Hash for TieUdf {
    fn hash<H: Hasher>(&self, state: &mut H) {
        ("sapa_tie", self.seed).hash(state)
    }
}

impl ScalarUDFImpl for TieUdf {
    fn name(&self) -> &str {
        "sapa_tie"
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, _arg_types: &[DataType]) -> DfResult<DataType> {
        Ok(DataType::UInt64)
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> DfResult<ColumnarValue> {
        let arrays = ColumnarValue::values_to_arrays(&args.args)?;
        if arrays.iter().any(|a| a.logical_null_count() > 0) {
            return exec_err!("sapa_tie: episode, step and file must not be NULL");
        }
        let place = BatchPlace { path: Path::new("sapa_tie"), first_row: 0 };
        let episodes = columns::trajectory_keys(&arrays[0], "episode", place).map_err(df_error)?;
        let steps = arrow::compute::cast(&arrays[1], &DataType::Int64)?;
        let steps = steps.as_primitive::<Int64Type>();
        if let Some(bad) = steps.values().iter().find(|&&s| s < 0) {
            return exec_err!("sapa_tie: step must be >= 0, got {bad}");
        }
        let files = match arrays.get(2) {
            Some(files) => Some(arrow::compute::cast(files, &DataType::Utf8)?),
            None => None,
        };
        let files = files.as_ref().map(|f| f.as_string::<i32>());
        let keys = episodes.iter().enumerate().map(|(i, key)| {
            let scope = files.map_or(KeyScope::Dataset, |f| KeyScope::File(f.value(i)));
            crate::selection::tie_key(
                &TrajectoryRng::new(self.seed, Purpose::RandomSelection, scope, key),
                steps.value(i) as usize,
            )
        });
        Ok(ColumnarValue::Array(Arc::new(UInt64Array::from_iter_values(keys))))
    }
}
