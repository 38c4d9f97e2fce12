//! Writing one output shard in the input's own layout, changing only the action column.
//!
//! Every column chunk other than the action column's is copied from the input byte for byte
//! (parquet's `append_column`: no decoding, no re-encoding); the action column is encoded anew,
//! row group by row group, at the input's exact row-group boundaries and with its codec. So the
//! output differs from the input only in the action column's chunks and the footer, and those
//! bytes of the input are all `restore` needs to give the input back exactly (see
//! [`super::originals`]).

use std::fs::File;
use std::ops::Range;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, RecordBatch, new_empty_array};
use arrow::datatypes::{FieldRef, SchemaRef};
use parquet::arrow::arrow_writer::{ArrowRowGroupWriterFactory, compute_leaves};
use parquet::column::writer::ColumnCloseResult;
use parquet::file::metadata::{ColumnChunkMetaData, KeyValue, ParquetMetaData};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::types::ColumnPath;
use tempfile::NamedTempFile;

use super::{PROVENANCE_KEY, replace_path, temp_file_for};
use crate::error::{Error, Result};

/// The leaf columns (in the Parquet schema's order) that hold the top-level field `column`.
pub fn leaves_of(metadata: &ParquetMetaData, column: &str) -> Range<usize> {
    let leaves = metadata.file_metadata().schema_descr().columns();
    let first = leaves.iter().position(|c| c.path().parts()[0] == column).unwrap_or(leaves.len());
    let count = leaves[first..].iter().take_while(|c| c.path().parts()[0] == column).count();
    first..first + count
}

/// Writer settings for the re-encoded action column: the input's codec for each column, and
/// chunk statistics only (what pyarrow writes by default; copied chunks bring their own).
pub(crate) fn properties_like(metadata: &ParquetMetaData) -> WriterProperties {
    let mut builder = WriterProperties::builder().set_statistics_enabled(EnabledStatistics::Chunk);
    if let Some(first) = metadata.row_groups().first() {
        for column in first.columns() {
            builder = builder.set_column_compression(
                ColumnPath::new(column.column_path().parts().to_vec()),
                column.compression(),
            );
        }
    }
    builder.build()
}

/// What `append_column` needs to splice an input chunk in unchanged.
///
/// The splice moves every offset by the chunk's new place, which is right only for offsets
/// inside the chunk. A chunk without data pages (an empty row group's: pyarrow writes a
/// dictionary page, or nothing, and 0 as the data page offset) would come out with an offset
/// far before its chunk, negative when the output is shorter up to there, and pyarrow refuses
/// such a file. So such a chunk's data page offset is its start, as it is for a chunk whose
/// first page holds data.
fn copied_chunk(
    chunk: &ColumnChunkMetaData,
    rows: i64,
) -> parquet::errors::Result<ColumnCloseResult> {
    let start = chunk.dictionary_page_offset().unwrap_or_else(|| chunk.data_page_offset());
    let inside = (start..=start + chunk.compressed_size()).contains(&chunk.data_page_offset());
    let metadata = if inside {
        chunk.clone()
    } else {
        chunk.clone().into_builder().set_data_page_offset(start).build()?
    };
    Ok(ColumnCloseResult {
        bytes_written: chunk.compressed_size() as u64,
        rows_written: rows as u64,
        metadata,
        bloom_filter: None,
        column_index: None,
        offset_index: None,
    })
}

/// Writes a shard into a temporary file beside its destination, splicing the input's chunks.
pub struct LayoutWriter {
    writer: SerializedFileWriter<File>,
    temp: NamedTempFile,
    input: File,
    input_metadata: Arc<ParquetMetaData>,
    factory: ArrowRowGroupWriterFactory,
    action_field: FieldRef,
    action_index: usize,
    action_leaves: Range<usize>,
    next_group: usize,
    /// Action values of rows not yet written, in order.
    pending: Vec<ArrayRef>,
    pending_rows: usize,
}

impl LayoutWriter {
    /// A writer for the output of `input_path` (whose Arrow schema and metadata are given) at
    /// `dest`; `action_column` is the one column whose values the written batches may change.
    pub fn create(
        dest: &Path,
        input_path: &Path,
        schema: SchemaRef,
        input_metadata: &Arc<ParquetMetaData>,
        action_column: &str,
    ) -> Result<Self> {
        let (action_index, action_field) = schema
            .column_with_name(action_column)
            .ok_or_else(|| Error::file(input_path, format!("has no column '{action_column}'")))?;
        let action_field = Arc::new(action_field.clone());
        let input = File::open(input_path).map_err(|e| Error::io(input_path, e))?;
        let temp = temp_file_for(dest)?;
        let file = temp.reopen().map_err(|e| Error::io(temp.path(), e))?;
        super::copy_permissions(input_path, temp.path())?;
        let parquet_schema = input_metadata.file_metadata().schema_descr().root_schema_ptr();
        let mut writer = SerializedFileWriter::new(
            file,
            parquet_schema,
            Arc::new(properties_like(input_metadata)),
        )
        .map_err(|e| Error::parquet(dest, e))?;
        // The input's key-value metadata travels on as it was (its embedded Arrow schema too: the
        // columns are the same); only an earlier run's provenance is replaced.
        for kv in input_metadata.file_metadata().key_value_metadata().into_iter().flatten() {
            if kv.key != PROVENANCE_KEY {
                writer.append_key_value_metadata(kv.clone());
            }
        }
        let factory = ArrowRowGroupWriterFactory::new(&writer, schema.clone());
        let action_leaves = leaves_of(input_metadata, action_column);
        Ok(LayoutWriter {
            writer,
            temp,
            input,
            input_metadata: input_metadata.clone(),
            factory,
            action_field,
            action_index,
            action_leaves,
            next_group: 0,
            pending: Vec::new(),
            pending_rows: 0,
        })
    }

    /// Takes the next rows of the shard (in order); only their action column is read.
    pub fn write(&mut self, batch: &RecordBatch) -> Result<()> {
        self.pending.push(batch.column(self.action_index).clone());
        self.pending_rows += batch.num_rows();
        while let Some(group) = self.input_metadata.row_groups().get(self.next_group) {
            if self.pending_rows < group.num_rows() as usize {
                break;
            }
            self.write_group()?;
        }
        if self.next_group == self.input_metadata.num_row_groups() && self.pending_rows > 0 {
            return Err(Error::file(
                self.temp.path(),
                "more rows written than the input shard holds",
            ));
        }
        Ok(())
    }

    /// Writes the next row group: the input's chunks copied, the action column from `pending`.
    fn write_group(&mut self) -> Result<()> {
        let path = self.temp.path().to_path_buf();
        let err = |e: parquet::errors::ParquetError| Error::parquet(&path, e);
        let metadata = self.input_metadata.clone();
        let group = metadata.row_group(self.next_group);
        let rows = group.num_rows() as usize;
        let all = match self.pending.len() {
            0 => new_empty_array(self.action_field.data_type()),
            1 => self.pending[0].clone(),
            _ => {
                arrow::compute::concat(&self.pending.iter().map(|a| a.as_ref()).collect::<Vec<_>>())
                    .map_err(|e| Error::arrow("joining action values", e))?
            }
        };
        let (values, rest) = (all.slice(0, rows), all.slice(rows, all.len() - rows));
        self.pending = if rest.is_empty() { Vec::new() } else { vec![rest] };
        self.pending_rows -= rows;

        let mut writers = self.factory.create_column_writers(self.next_group).map_err(err)?;
        let mut chunks = Vec::with_capacity(self.action_leaves.len());
        let leaves = compute_leaves(&self.action_field, &values).map_err(err)?;
        for (mut writer, leaf) in writers.drain(self.action_leaves.clone()).zip(leaves) {
            writer.write(&leaf).map_err(err)?;
            let mut chunk = writer.close().map_err(err)?;
            // The copied chunks come without page indexes (their input's are not carried), and
            // a file's page index must cover every chunk or none: none, as pyarrow writes.
            chunk.close_mut().offset_index = None;
            chunk.close_mut().column_index = None;
            chunks.push(chunk);
        }
        let mut chunks = chunks.into_iter();
        let mut out = self.writer.next_row_group().map_err(err)?;
        for (c, chunk) in group.columns().iter().enumerate() {
            if self.action_leaves.contains(&c) {
                chunks.next().expect("one chunk per action leaf").append_to_row_group(&mut out)
            } else {
                copied_chunk(chunk, group.num_rows())
                    .and_then(|copied| out.append_column(&self.input, copied))
            }
            .map_err(err)?;
        }
        out.close().map_err(err)?;
        self.next_group += 1;
        Ok(())
    }

    pub fn add_metadata(&mut self, key: &str, value: String) {
        self.writer.append_key_value_metadata(KeyValue::new(key.to_string(), value));
    }

    /// Writes any remaining (empty) row groups and the footer.
    fn close(mut self) -> Result<NamedTempFile> {
        while self.next_group < self.input_metadata.num_row_groups() {
            if self.pending_rows
                < self.input_metadata.row_group(self.next_group).num_rows() as usize
            {
                return Err(Error::file(
                    self.temp.path(),
                    "fewer rows written than the input shard holds",
                ));
            }
            self.write_group()?;
        }
        self.writer.close().map_err(|e| Error::parquet(self.temp.path(), e))?;
        let input_rows: Vec<i64> =
            self.input_metadata.row_groups().iter().map(|g| g.num_rows()).collect();
        super::check_written(self.temp.path(), super::ExpectedRows::PerRowGroup(&input_rows))?;
        Ok(self.temp)
    }

    /// Finishes the file and renames it to `dest`.
    pub fn commit(self, dest: &Path, force: bool) -> Result<()> {
        let temp = self.close()?;
        let temp_path = temp.path().to_path_buf();
        let (_, path) = temp.keep().map_err(|e| Error::io(&temp_path, e.error))?;
        replace_path(&path, dest, force).inspect_err(|_| {
            let _ = std::fs::remove_file(&path);
        })
    }

    /// Finishes the file in place (for files inside a staging directory).
    pub fn finish_into(self, dest: &Path) -> Result<()> {
        let temp = self.close()?;
        temp.persist(dest).map_err(|e| Error::io(dest, e.error))?;
        Ok(())
    }
}
