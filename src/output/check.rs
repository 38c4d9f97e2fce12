//! A last look at a file we wrote, before it is renamed into place.
//!
//! Readers differ in what they forgive: pyarrow refuses a column chunk whose offsets fall outside
//! the file ("Invalid column metadata (corrupt file?)") where polars and DuckDB read on. So every
//! output shard's footer is read back and checked (cheap: the footer only) before the rename,
//! and a file that fails is never committed, whatever the cause.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use parquet::file::metadata::ParquetMetaDataReader;

use crate::error::{Error, Result};

/// What the written file must hold: the rows of each row group (the input's, for a spliced
/// output), or only the total (for a file written anew).
pub enum ExpectedRows<'a> {
    PerRowGroup(&'a [i64]),
    Total(i64),
}

/// Checks the footer of the Parquet file at `path`: the row counts are `expected`, and every
/// column chunk lies inside the file's data (after the leading magic, before the footer) with
/// its data page offset within the chunk.
pub fn check_written(path: &Path, expected: ExpectedRows) -> Result<()> {
    let bad =
        |what: String| Error::file(path, format!("was written wrong and is not committed: {what}"));
    let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
    let length = file.metadata().map_err(|e| Error::io(path, e))?.len();
    if length < 12 {
        return Err(bad(format!("{length} bytes is too short for a Parquet file")));
    }
    let mut tail = [0u8; 8];
    file.seek(SeekFrom::End(-8))
        .and_then(|_| file.read_exact(&mut tail))
        .map_err(|e| Error::io(path, e))?;
    let footer = u32::from_le_bytes(tail[..4].try_into().expect("4 bytes")) as u64;
    let data_end = length
        .checked_sub(8 + footer)
        .ok_or_else(|| bad(format!("a footer of {footer} bytes in a file of {length}")))?
        as i64;
    let metadata = ParquetMetaDataReader::new()
        .parse_and_finish(&file)
        .map_err(|e| Error::parquet(path, e))?;

    let rows: Vec<i64> = metadata.row_groups().iter().map(|g| g.num_rows()).collect();
    match expected {
        ExpectedRows::PerRowGroup(want) if rows != want => {
            return Err(bad(format!("row groups of {rows:?} rows, the input's are {want:?}")));
        }
        ExpectedRows::Total(want) if rows.iter().sum::<i64>() != want => {
            return Err(bad(format!("{} rows, expected {want}", rows.iter().sum::<i64>())));
        }
        _ => {}
    }
    for (g, group) in metadata.row_groups().iter().enumerate() {
        for chunk in group.columns() {
            let data = chunk.data_page_offset();
            let start = chunk.dictionary_page_offset().unwrap_or(data);
            let end = start.checked_add(chunk.compressed_size()).unwrap_or(i64::MAX);
            if start < 4
                || chunk.compressed_size() < 0
                || end > data_end
                || !(start..=end).contains(&data)
            {
                return Err(bad(format!(
                    "row group {g}, column '{}': chunk at {start}..{end} with its data pages from {data}, outside the file's data (4..{data_end})",
                    chunk.column_path()
                )));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use arrow::array::{Int64Array, RecordBatch};
    use parquet::arrow::ArrowWriter;
    use parquet::file::properties::WriterProperties;

    use super::*;

    /// A file of 10 rows in row groups of 4, 4 and 2.
    fn written(dir: &Path) -> std::path::PathBuf {
        let path = dir.join("t.parquet");
        let batch =
            RecordBatch::try_from_iter([("x", Arc::new(Int64Array::from_iter_values(0..10)) as _)])
                .unwrap();
        let properties = WriterProperties::builder().set_max_row_group_row_count(Some(4)).build();
        let mut writer =
            ArrowWriter::try_new(File::create(&path).unwrap(), batch.schema(), Some(properties))
                .unwrap();
        writer.write(&batch).unwrap();
        writer.close().unwrap();
        path
    }

    #[test]
    fn a_sound_file_passes_with_its_row_groups_or_its_total() {
        let dir = tempfile::tempdir().unwrap();
        let path = written(dir.path());
        check_written(&path, ExpectedRows::PerRowGroup(&[4, 4, 2])).unwrap();
        check_written(&path, ExpectedRows::Total(10)).unwrap();
    }

    #[test]
    fn other_row_groups_or_a_cut_file_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = written(dir.path());
        let err =
            check_written(&path, ExpectedRows::PerRowGroup(&[4, 0, 4, 2])).unwrap_err().to_string();
        assert!(
            err.contains("t.parquet") && err.contains("[4, 4, 2]") && err.contains("not committed"),
            "{err}"
        );
        assert!(check_written(&path, ExpectedRows::Total(11)).is_err());
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        assert!(check_written(&path, ExpectedRows::Total(10)).is_err(), "a file cut in half");
    }
}
