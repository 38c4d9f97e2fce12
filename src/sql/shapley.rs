//! `sapa_shapley(score)` and `sapa_tss(score)` as window functions.
//!
//! The evaluator does not use the SQL window frame: it declares through `get_range` the rows
//! `idx - h ..= idx + h` (clipped to the partition) that the value of row `idx` depends on and
//! supports bounded execution, so DataFusion keeps only those rows in memory (the path of
//! `LEAD`/`LAG`) and emits a row once its window is complete or its partition ended. Each value
//! is then one dot product with the cached window weights (`crate::shapley`).

use std::hash::{Hash, Hasher};
use std::ops::Range;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef};
use arrow::datatypes::{DataType, Field, FieldRef, Float32Type};
use datafusion::common::{Result as DfResult, ScalarValue};
use datafusion::logical_expr::function::{PartitionEvaluatorArgs, WindowUDFFieldArgs};
use datafusion::logical_expr::{PartitionEvaluator, Signature, Volatility, WindowUDFImpl};

use crate::shapley::ShapleyWeights;

#[derive(Clone, Debug)]
pub enum ShapleyKind {
    /// SAPA's conditional Shapley value over the +-h window.
    Conditional(Arc<ShapleyWeights>),
    /// The traditional value x_t - mu (baseline TSS).
    Traditional,
}

#[derive(Debug)]
pub struct ShapleyUdwf {
    kind: ShapleyKind,
    mean: f64,
    key: Arc<super::FunctionKey>,
    signature: Signature,
}

impl ShapleyUdwf {
    pub fn new(kind: ShapleyKind, mean: f64, key: Arc<super::FunctionKey>) -> Self {
        let signature = Signature::uniform(1, vec![DataType::Float32], Volatility::Immutable);
        ShapleyUdwf { kind, mean, key, signature }
    }

    pub(crate) fn key(&self) -> Arc<super::FunctionKey> {
        self.key.clone()
    }
}

impl PartialEq for ShapleyUdwf {
    fn eq(&self, other: &Self) -> bool {
        self.name() == other.name() && self.key == other.key
    }
}
impl Eq for ShapleyUdwf {}
impl Hash for ShapleyUdwf {
    fn hash<H: Hasher>(&self, state: &mut H) {
        (self.name(), self.key.to_blob()).hash(state)
    }
}

impl WindowUDFImpl for ShapleyUdwf {
    fn name(&self) -> &str {
        match self.kind {
            ShapleyKind::Conditional(_) => "sapa_shapley",
            ShapleyKind::Traditional => "sapa_tss",
        }
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn partition_evaluator(
        &self,
        _args: PartitionEvaluatorArgs,
    ) -> DfResult<Box<dyn PartitionEvaluator>> {
        Ok(Box::new(ShapleyEvaluator { kind: self.kind.clone(), mean: self.mean, next_row: 0 }))
    }

    fn field(&self, field_args: WindowUDFFieldArgs) -> DfResult<FieldRef> {
        Ok(Arc::new(Field::new(field_args.name(), DataType::Float64, true)))
    }
}

#[derive(Debug)]
struct ShapleyEvaluator {
    kind: ShapleyKind,
    mean: f64,
    /// Rows of this partition evaluated so far: the partition-relative index of the next row.
    /// DataFusion evaluates each row once, in order (both on the bounded path and in
    /// `evaluate_all`), and `range` alone is ambiguous when a window is clipped at both ends.
    next_row: usize,
}

impl ShapleyEvaluator {
    fn half_width(&self) -> usize {
        match &self.kind {
            ShapleyKind::Conditional(w) => w.half_width(),
            ShapleyKind::Traditional => 0,
        }
    }
}

impl PartitionEvaluator for ShapleyEvaluator {
    fn supports_bounded_execution(&self) -> bool {
        true
    }

    fn uses_window_frame(&self) -> bool {
        false
    }

    fn is_causal(&self) -> bool {
        // Row t needs rows up to t + h: its value waits for them (or for the partition's end).
        self.half_width() == 0
    }

    fn get_range(&self, idx: usize, n_rows: usize) -> DfResult<Range<usize>> {
        let h = self.half_width();
        Ok(idx.saturating_sub(h)..(idx + h + 1).min(n_rows))
    }

    fn evaluate(&mut self, values: &[ArrayRef], range: &Range<usize>) -> DfResult<ScalarValue> {
        let scores = arrow::array::AsArray::as_primitive::<Float32Type>(values[0].as_ref());
        let t = self.next_row;
        self.next_row += 1;
        // The window of partition row t starts at max(t - h, 0), so t sits min(t, h) into it.
        let position = t.min(self.half_width());
        let idx = range.start + position;
        if (range.start..range.end).any(|i| scores.is_null(i)) {
            return Ok(ScalarValue::Float64(None));
        }
        let value = match &self.kind {
            ShapleyKind::Traditional => scores.value(idx) as f64 - self.mean,
            ShapleyKind::Conditional(weights) => weights
                .weights(range.end - range.start, position)
                .iter()
                .zip(range.clone())
                .map(|(w, i)| w * (scores.value(i) as f64 - self.mean))
                .sum(),
        };
        Ok(ScalarValue::Float64(Some(value)))
    }
}
