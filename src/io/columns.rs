//! Pulling typed values out of Arrow columns, with errors that name file, row and column.
//!
//! Vectors (observations, actions) may be `fixed_size_list`, `list` or `large_list` of float32
//! or float64, or, for a 1-dim feature, a plain float32/float64 column (as LeRobot writes shape
//! (1,)); every row must have the same length, no nulls and only finite values.

use std::path::Path;

use arrow::array::{
    Array, ArrayRef, AsArray, FixedSizeListArray, GenericListArray, OffsetSizeTrait, RecordBatch,
};
use arrow::datatypes::{DataType, Float32Type, Float64Type};

use crate::error::{Error, Result};
use crate::trajectory_key::TrajectoryKey;

/// Where a batch sits, for error messages.
#[derive(Clone, Copy, Debug)]
pub struct BatchPlace<'a> {
    pub path: &'a Path,
    /// Row number of the batch's first row within the file.
    pub first_row: u64,
}

impl BatchPlace<'_> {
    pub fn error(&self, row_in_batch: usize, column: &str, message: impl Into<String>) -> Error {
        Error::data(self.path, self.first_row + row_in_batch as u64, column, message)
    }
}

/// Reads a vector column into a row-major `Vec<f32>` of `rows * dim` values. `dim` is the
/// expected width (from the models); `None` takes it from the first row.
pub fn vectors(
    array: &ArrayRef,
    column: &str,
    expected_dim: Option<usize>,
    place: BatchPlace,
) -> Result<(Vec<f32>, usize)> {
    let of_floats = match array.data_type() {
        DataType::FixedSizeList(item, _) | DataType::List(item) | DataType::LargeList(item) => {
            matches!(item.data_type(), DataType::Float32 | DataType::Float64)
        }
        // A 1-dim feature stored as a plain float column (LeRobot writes shape (1,) that way).
        DataType::Float32 | DataType::Float64 if matches!(expected_dim, None | Some(1)) => {
            check_no_nulls(array.as_ref(), column, place, "value")?;
            let flat = floats(array, column, place)?;
            check_finite(&flat, 1, column, place)?;
            return Ok((flat, 1));
        }
        _ => false,
    };
    // The element type first: a list of lists (nested too deep) must not read as a shape error.
    if !of_floats {
        return Err(Error::file(
            place.path,
            format!(
                "column '{column}' has type {}; expected a fixed_size_list, list or large_list of float32/float64",
                array.data_type()
            ),
        ));
    }
    match array.data_type() {
        DataType::FixedSizeList(_, width) => {
            let list = array.as_fixed_size_list();
            let width = *width as usize;
            check_dim(width, expected_dim, column, place)?;
            fixed_size(list, width, column, place).map(|v| (v, width))
        }
        DataType::List(_) => variable(array.as_list::<i32>(), column, expected_dim, place),
        DataType::LargeList(_) => variable(array.as_list::<i64>(), column, expected_dim, place),
        other => Err(Error::file(
            place.path,
            format!(
                "column '{column}' has type {other}; expected a fixed_size_list, list or large_list of float32/float64"
            ),
        )),
    }
}

fn check_dim(width: usize, expected: Option<usize>, column: &str, place: BatchPlace) -> Result<()> {
    match expected {
        Some(dim) if dim != width => Err(place.error(
            0,
            column,
            format!("vectors have {width} values, the models expect {dim}"),
        )),
        _ => Ok(()),
    }
}

fn check_no_nulls(array: &dyn Array, column: &str, place: BatchPlace, what: &str) -> Result<()> {
    if array.null_count() > 0 {
        let row = (0..array.len()).find(|&i| array.is_null(i)).unwrap_or(0);
        return Err(place.error(row, column, format!("null {what}")));
    }
    Ok(())
}

fn fixed_size(
    list: &FixedSizeListArray,
    width: usize,
    column: &str,
    place: BatchPlace,
) -> Result<Vec<f32>> {
    check_no_nulls(list, column, place, "vector")?;
    // The child array may be longer than rows * width when the list array is a slice.
    let values = list.values().slice(list.value_offset(0).max(0) as usize, list.len() * width);
    let flat = floats(&values, column, place)?;
    check_finite(&flat, width, column, place)?;
    Ok(flat)
}

fn variable<O: OffsetSizeTrait>(
    list: &GenericListArray<O>,
    column: &str,
    expected: Option<usize>,
    place: BatchPlace,
) -> Result<(Vec<f32>, usize)> {
    check_no_nulls(list, column, place, "vector")?;
    let offsets = list.value_offsets();
    let width = expected
        .unwrap_or_else(|| if list.is_empty() { 0 } else { (offsets[1] - offsets[0]).as_usize() });
    for row in 0..list.len() {
        let len = (offsets[row + 1] - offsets[row]).as_usize();
        if len != width {
            return Err(place.error(
                row,
                column,
                format!("vector has {len} values, expected {width} (ragged or wrong dimension)"),
            ));
        }
    }
    let start = offsets[0].as_usize();
    let values = list.values().slice(start, list.len() * width);
    let flat = floats(&values, column, place)?;
    check_finite(&flat, width.max(1), column, place)?;
    Ok((flat, width))
}

fn floats(values: &ArrayRef, column: &str, place: BatchPlace) -> Result<Vec<f32>> {
    if values.null_count() > 0 {
        return Err(place.error(0, column, "vector contains null elements"));
    }
    match values.data_type() {
        DataType::Float32 => Ok(values.as_primitive::<Float32Type>().values().to_vec()),
        DataType::Float64 => {
            Ok(values.as_primitive::<Float64Type>().values().iter().map(|&v| v as f32).collect())
        }
        other => Err(Error::file(
            place.path,
            format!("column '{column}' holds {other} values; expected float32 or float64"),
        )),
    }
}

fn check_finite(flat: &[f32], width: usize, column: &str, place: BatchPlace) -> Result<()> {
    if let Some(i) = flat.iter().position(|v| !v.is_finite()) {
        return Err(place.error(
            i / width,
            column,
            format!("non-finite value {} at index {}", flat[i], i % width),
        ));
    }
    Ok(())
}

/// Reads an episode-id column of any integer or string type.
pub fn trajectory_keys(
    array: &ArrayRef,
    column: &str,
    place: BatchPlace,
) -> Result<Vec<TrajectoryKey>> {
    check_no_nulls(array.as_ref(), column, place, "trajectory id")?;
    use arrow::datatypes::*;
    let ints = |values: Vec<i64>| Ok(values.into_iter().map(TrajectoryKey::Int).collect());
    match array.data_type() {
        DataType::Int8 => {
            ints(array.as_primitive::<Int8Type>().values().iter().map(|&v| v as i64).collect())
        }
        DataType::Int16 => {
            ints(array.as_primitive::<Int16Type>().values().iter().map(|&v| v as i64).collect())
        }
        DataType::Int32 => {
            ints(array.as_primitive::<Int32Type>().values().iter().map(|&v| v as i64).collect())
        }
        DataType::Int64 => ints(array.as_primitive::<Int64Type>().values().to_vec()),
        DataType::UInt8 => {
            ints(array.as_primitive::<UInt8Type>().values().iter().map(|&v| v as i64).collect())
        }
        DataType::UInt16 => {
            ints(array.as_primitive::<UInt16Type>().values().iter().map(|&v| v as i64).collect())
        }
        DataType::UInt32 => {
            ints(array.as_primitive::<UInt32Type>().values().iter().map(|&v| v as i64).collect())
        }
        // u64 ids above i64::MAX keep their bit pattern: identity, not order, is what matters.
        DataType::UInt64 => {
            ints(array.as_primitive::<UInt64Type>().values().iter().map(|&v| v as i64).collect())
        }
        DataType::Utf8 => Ok(array
            .as_string::<i32>()
            .iter()
            .map(|s| TrajectoryKey::Text(s.unwrap_or("").to_string()))
            .collect()),
        DataType::LargeUtf8 => Ok(array
            .as_string::<i64>()
            .iter()
            .map(|s| TrajectoryKey::Text(s.unwrap_or("").to_string()))
            .collect()),
        DataType::Utf8View => Ok(array
            .as_string_view()
            .iter()
            .map(|s| TrajectoryKey::Text(s.unwrap_or("").to_string()))
            .collect()),
        // pandas and pyarrow often write ids dictionary-encoded: the values are the ids, so an
        // encoded column keys trajectories exactly as its plain copy does.
        DataType::Dictionary(_, values) => {
            let plain = arrow::compute::cast(array, values).map_err(|e| {
                Error::file(
                    place.path,
                    format!("trajectory id column '{column}': cannot decode its dictionary: {e}"),
                )
            })?;
            trajectory_keys(&plain, column, place)
        }
        other => Err(Error::file(
            place.path,
            format!(
                "trajectory id column '{column}' has type {other}; expected an integer or string type"
            ),
        )),
    }
}

/// Reads an end-of-trajectory marker column: bool, or numeric 0/1.
pub fn flags(array: &ArrayRef, column: &str, place: BatchPlace) -> Result<Vec<bool>> {
    check_no_nulls(array.as_ref(), column, place, "end marker")?;
    if let Some(b) = array.as_boolean_opt() {
        return Ok(b.values().iter().collect());
    }
    let as_f64 = arrow::compute::cast(array, &DataType::Float64).map_err(|_| {
        Error::file(
            place.path,
            format!(
                "column '{column}' has type {}; expected bool or numeric 0/1",
                array.data_type()
            ),
        )
    })?;
    let values = as_f64.as_primitive::<Float64Type>().values();
    values
        .iter()
        .enumerate()
        .map(|(row, &v)| match v {
            0.0 => Ok(false),
            1.0 => Ok(true),
            other => {
                Err(place.error(row, column, format!("end marker must be 0 or 1, found {other}")))
            }
        })
        .collect()
}

/// Reads a scalar float column (rewards) as f32.
pub fn scalars(array: &ArrayRef, column: &str, place: BatchPlace) -> Result<Vec<f32>> {
    check_no_nulls(array.as_ref(), column, place, "value")?;
    let cast = arrow::compute::cast(array, &DataType::Float32).map_err(|_| {
        Error::file(
            place.path,
            format!("column '{column}' has type {}; expected float32/float64", array.data_type()),
        )
    })?;
    let values = cast.as_primitive::<Float32Type>().values().to_vec();
    if let Some(row) = values.iter().position(|v| !v.is_finite()) {
        return Err(place.error(row, column, format!("non-finite value {}", values[row])));
    }
    Ok(values)
}

/// Returns a copy of a vector column with the given rows replaced (`values` row-major, one
/// vector per entry of `rows`), keeping its exact type, field, offsets and untouched values.
pub fn patch_vectors(
    array: &ArrayRef,
    rows: &[usize],
    values: &[f64],
) -> Result<ArrayRef, arrow::error::ArrowError> {
    use arrow::array::{FixedSizeListArray, Float32Array, Float64Array, GenericListArray};
    use std::sync::Arc;
    if rows.is_empty() {
        return Ok(array.clone());
    }
    fn patch_child(
        child: &ArrayRef,
        starts: &[usize],
        width: usize,
        values: &[f64],
    ) -> Result<ArrayRef, arrow::error::ArrowError> {
        match child.data_type() {
            DataType::Float32 => {
                let mut data = child.as_primitive::<Float32Type>().values().to_vec();
                for (i, &start) in starts.iter().enumerate() {
                    for j in 0..width {
                        data[start + j] = values[i * width + j] as f32;
                    }
                }
                Ok(Arc::new(Float32Array::from(data)))
            }
            DataType::Float64 => {
                let mut data = child.as_primitive::<Float64Type>().values().to_vec();
                for (i, &start) in starts.iter().enumerate() {
                    for j in 0..width {
                        data[start + j] = values[i * width + j];
                    }
                }
                Ok(Arc::new(Float64Array::from(data)))
            }
            other => Err(arrow::error::ArrowError::InvalidArgumentError(format!(
                "cannot patch {other} vectors"
            ))),
        }
    }
    fn patch_list<O: OffsetSizeTrait>(
        list: &GenericListArray<O>,
        rows: &[usize],
        values: &[f64],
    ) -> Result<ArrayRef, arrow::error::ArrowError> {
        let width = values.len() / rows.len();
        let starts: Vec<usize> = rows.iter().map(|&r| list.value_offsets()[r].as_usize()).collect();
        let child = patch_child(list.values(), &starts, width, values)?;
        let field = match list.data_type() {
            DataType::List(f) | DataType::LargeList(f) => f.clone(),
            _ => unreachable!(),
        };
        Ok(Arc::new(GenericListArray::<O>::try_new(
            field,
            list.offsets().clone(),
            child,
            list.nulls().cloned(),
        )?))
    }
    match array.data_type() {
        DataType::Float32 | DataType::Float64 => patch_child(array, rows, 1, values),
        DataType::FixedSizeList(field, width) => {
            let list = array.as_fixed_size_list();
            let w = *width as usize;
            let starts: Vec<usize> = rows.iter().map(|&r| list.value_offset(r) as usize).collect();
            let child = patch_child(list.values(), &starts, w, values)?;
            Ok(Arc::new(FixedSizeListArray::try_new(
                field.clone(),
                *width,
                child,
                list.nulls().cloned(),
            )?))
        }
        DataType::List(_) => patch_list(array.as_list::<i32>(), rows, values),
        DataType::LargeList(_) => patch_list(array.as_list::<i64>(), rows, values),
        other => Err(arrow::error::ArrowError::InvalidArgumentError(format!(
            "cannot patch a column of type {other}"
        ))),
    }
}

/// `batch` with the vectors of `column` at `rows` replaced (see [`patch_vectors`]); every other
/// column is shared, not copied.
pub fn with_patched_vectors(
    batch: &RecordBatch,
    column: &str,
    rows: &[usize],
    values: &[f64],
) -> Result<RecordBatch, arrow::error::ArrowError> {
    let index = batch.schema().index_of(column)?;
    let mut columns = batch.columns().to_vec();
    columns[index] = patch_vectors(batch.column(index), rows, values)?;
    RecordBatch::try_new(batch.schema(), columns)
}

/// The exact stored values of one vector (float64 children read as float64, so the audit can
/// restore them bit for bit).
pub fn exact_vector(column: &ArrayRef, row: usize, width: usize) -> Vec<f64> {
    let (values, start) = match column.data_type() {
        DataType::Float32 | DataType::Float64 => (column.clone(), row),
        DataType::FixedSizeList(..) => {
            let list = column.as_fixed_size_list();
            (list.values().clone(), list.value_offset(row) as usize)
        }
        DataType::List(_) => {
            let list = column.as_list::<i32>();
            (list.values().clone(), list.value_offsets()[row] as usize)
        }
        _ => {
            let list = column.as_list::<i64>();
            (list.values().clone(), list.value_offsets()[row] as usize)
        }
    };
    match values.data_type() {
        DataType::Float64 => {
            values.as_primitive::<Float64Type>().values()[start..start + width].to_vec()
        }
        _ => values.as_primitive::<Float32Type>().values()[start..start + width]
            .iter()
            .map(|&v| v as f64)
            .collect(),
    }
}
