//! Stand-ins an executor plans with when it must refuse a function, and a test hook.
//!
//! An error raised while an executor decodes a task reaches the client only as "task could not
//! be prepared or was rejected by executor" (Ballista 55.0.0 keeps the text in the executor's
//! log). An error raised while a function *runs* travels whole. So an executor that cannot run a
//! function (another bundle) decodes it into one of these, which fail with the reason when run.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use arrow::array::ArrayRef;
use arrow::datatypes::{DataType, Field, FieldRef};
use datafusion::common::{Result as DfResult, ScalarValue, exec_err};
use datafusion::logical_expr::function::{PartitionEvaluatorArgs, WindowUDFFieldArgs};
use datafusion::logical_expr::{
    ColumnarValue, PartitionEvaluator, ScalarFunctionArgs, ScalarUDF, ScalarUDFImpl, Signature,
    Volatility, WindowUDFImpl,
};

#[derive(Debug, PartialEq, Eq, Hash)]
pub(super) struct RefusedUdf {
    name: String,
    message: String,
    /// What planning is told it returns (by-name stand-ins are planned like the real function).
    return_type: DataType,
    signature: Signature,
}

impl RefusedUdf {
    pub(super) fn new(name: &str, message: String, return_type: DataType) -> Self {
        RefusedUdf {
            name: name.to_string(),
            message,
            return_type,
            signature: Signature::variadic_any(Volatility::Immutable),
        }
    }
}

impl ScalarUDFImpl for RefusedUdf {
    fn name(&self) -> &str {
        &self.name
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, _arg_types: &[DataType]) -> DfResult<DataType> {
        Ok(self.return_type.clone())
    }

    fn invoke_with_args(&self, _args: ScalarFunctionArgs) -> DfResult<ColumnarValue> {
        exec_err!("{}", self.message)
    }
}

#[derive(Debug, PartialEq, Eq, Hash)]
pub(super) struct RefusedUdwf {
    name: String,
    message: String,
    signature: Signature,
}

impl RefusedUdwf {
    pub(super) fn new(name: &str, message: String) -> Self {
        RefusedUdwf {
            name: name.to_string(),
            message,
            signature: Signature::variadic_any(Volatility::Immutable),
        }
    }
}

impl WindowUDFImpl for RefusedUdwf {
    fn name(&self) -> &str {
        &self.name
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    // Building the window expression asks for an evaluator and the field while decoding: both
    // must succeed (the SAPA window functions' own shape) and only evaluating fails.
    fn partition_evaluator(
        &self,
        _args: PartitionEvaluatorArgs,
    ) -> DfResult<Box<dyn PartitionEvaluator>> {
        Ok(Box::new(RefusedEvaluator { message: self.message.clone() }))
    }

    fn field(&self, field_args: WindowUDFFieldArgs) -> DfResult<FieldRef> {
        Ok(Arc::new(Field::new(field_args.name(), DataType::Float64, true)))
    }
}

#[derive(Debug)]
struct RefusedEvaluator {
    message: String,
}

impl PartitionEvaluator for RefusedEvaluator {
    fn supports_bounded_execution(&self) -> bool {
        true
    }

    fn uses_window_frame(&self) -> bool {
        false
    }

    fn evaluate(
        &mut self,
        _values: &[ArrayRef],
        _range: &std::ops::Range<usize>,
    ) -> DfResult<ScalarValue> {
        exec_err!("{}", self.message)
    }

    fn evaluate_all(&mut self, _values: &[ArrayRef], _num_rows: usize) -> DfResult<ArrayRef> {
        exec_err!("{}", self.message)
    }
}

/// Test hook: `sapa_score` on an executor started with `--test-delay-ms`, which prints
/// `sapa-cluster: EXECUTOR evaluating` once and then waits before each batch, so that a test can
/// kill the executor while a query is surely running there.
#[derive(Debug)]
pub(super) struct DelayedUdf {
    inner: ScalarUDF,
    executor: String,
    delay: Duration,
    announced: AtomicBool,
}

impl DelayedUdf {
    pub(super) fn new(inner: ScalarUDF, executor: String, delay: Duration) -> Self {
        DelayedUdf { inner, executor, delay, announced: AtomicBool::new(false) }
    }
}

impl PartialEq for DelayedUdf {
    fn eq(&self, other: &Self) -> bool {
        self.inner == other.inner && self.executor == other.executor && self.delay == other.delay
    }
}
impl Eq for DelayedUdf {}
impl std::hash::Hash for DelayedUdf {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        (&self.inner, &self.executor, self.delay).hash(state)
    }
}

impl ScalarUDFImpl for DelayedUdf {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn signature(&self) -> &Signature {
        self.inner.signature()
    }

    fn return_type(&self, arg_types: &[DataType]) -> DfResult<DataType> {
        self.inner.return_type(arg_types)
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> DfResult<ColumnarValue> {
        if !self.announced.swap(true, Ordering::SeqCst) {
            crate::console::print_line(&format!("{} {} evaluating", super::TAG, self.executor));
        }
        std::thread::sleep(self.delay);
        self.inner.invoke_with_args(args)
    }
}
