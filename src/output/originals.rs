//! What `restore` needs to give an input shard back byte for byte.
//!
//! The filter's output copies every column chunk except the action column's from its input
//! unchanged ([`super::LayoutWriter`]), so the input is those copied chunks plus everything
//! else: the header, the action column's chunks, any page indexes and the footer. That
//! "everything else" is recorded here for each shard, with where the copied chunks sit between
//! its pieces and the input's SHA-256. Restoring lays the pieces out again, taking each copied
//! chunk from the poisoned shard, and keeps the result only if its hash is the input's; the
//! records live beside the audit file, in `<audit>.originals.parquet` (one row per shard).
//!
//! Written by hand because no library restores a Parquet file's exact bytes: a writer (ours,
//! pyarrow's) re-encoding the original values reproduces the values, not the file.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom, Write};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, LargeBinaryArray, RecordBatch, StringArray, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef, UInt64Type};
use parquet::arrow::ArrowWriter;
use parquet::file::metadata::{ColumnChunkMetaData, ParquetMetaData, ParquetMetaDataReader};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
use crate::io::reader::{DEFAULT_BATCH_ROWS, ShardReader, column_of};

/// One piece of an input shard, in file order.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Piece {
    /// This many bytes of the recorded residual.
    Bytes(u64),
    /// A column chunk that the output holds unchanged.
    Chunk { row_group: usize, column: usize, length: u64 },
}

/// The record of one input shard.
#[derive(Clone, Debug, PartialEq)]
pub struct Originals {
    pub shard: String,
    pub length: u64,
    pub sha256: String,
    pub pieces: Vec<Piece>,
    /// The bytes of the `Bytes` pieces, concatenated.
    pub residual: Vec<u8>,
}

/// The companion file of an audit file: `x.parquet` -> `x.originals.parquet`.
pub fn companion_of(audit: &Path) -> PathBuf {
    let name = audit.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let stem = name.strip_suffix(".parquet").unwrap_or(&name);
    audit.with_file_name(format!("{stem}.originals.parquet"))
}

fn chunk_range(chunk: &ColumnChunkMetaData) -> Range<u64> {
    let start =
        chunk.dictionary_page_offset().unwrap_or_else(|| chunk.data_page_offset()).max(0) as u64;
    start..start + chunk.compressed_size().max(0) as u64
}

fn hex(digest: &[u8]) -> String {
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

impl Originals {
    /// Records the input shard at `path` (named `shard` in the audit), whose output copies every
    /// chunk except those of the leaf columns `changed`. `None` when its chunks overlap or leave
    /// the file (a damaged or unusual writer): then restore gives back the values only.
    pub fn of(
        path: &Path,
        shard: &str,
        metadata: &ParquetMetaData,
        changed: &Range<usize>,
    ) -> Result<Option<Self>> {
        let mut copied: Vec<(Range<u64>, usize, usize)> = Vec::new();
        for (g, group) in metadata.row_groups().iter().enumerate() {
            for (c, chunk) in group.columns().iter().enumerate() {
                if !changed.contains(&c) {
                    copied.push((chunk_range(chunk), g, c));
                }
            }
        }
        copied.sort_by_key(|(range, _, _)| range.start);
        let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
        let length = file.metadata().map_err(|e| Error::io(path, e))?.len();
        let (mut pieces, mut residual, mut hasher) = (Vec::new(), Vec::new(), Sha256::new());
        let mut position = 0u64;
        let mut buffer = vec![0u8; 1 << 16];
        let mut copy = |file: &mut File,
                        n: u64,
                        keep: bool,
                        residual: &mut Vec<u8>,
                        hasher: &mut Sha256|
         -> Result<()> {
            let mut left = n;
            while left > 0 {
                let take = left.min(buffer.len() as u64) as usize;
                file.read_exact(&mut buffer[..take]).map_err(|e| Error::io(path, e))?;
                hasher.update(&buffer[..take]);
                if keep {
                    residual.extend_from_slice(&buffer[..take]);
                }
                left -= take as u64;
            }
            Ok(())
        };
        for (range, row_group, column) in copied {
            if range.start < position || range.end > length {
                return Ok(None);
            }
            if range.start > position {
                copy(&mut file, range.start - position, true, &mut residual, &mut hasher)?;
                pieces.push(Piece::Bytes(range.start - position));
            }
            copy(&mut file, range.end - range.start, false, &mut residual, &mut hasher)?;
            pieces.push(Piece::Chunk { row_group, column, length: range.end - range.start });
            position = range.end;
        }
        if length > position {
            copy(&mut file, length - position, true, &mut residual, &mut hasher)?;
            pieces.push(Piece::Bytes(length - position));
        }
        Ok(Some(Originals {
            shard: shard.to_string(),
            length,
            sha256: hex(&hasher.finalize()),
            pieces,
            residual,
        }))
    }

    /// Rebuilds the input from the poisoned shard at `poisoned` into `out`. Returns false, with
    /// `out` left partly written, when the result would not be the input byte for byte (the
    /// poisoned shard was changed since, or belongs to another input).
    pub fn rebuild(&self, poisoned: &Path, out: &mut impl Write) -> Result<bool> {
        let mut file = File::open(poisoned).map_err(|e| Error::io(poisoned, e))?;
        let metadata = ParquetMetaDataReader::new()
            .parse_and_finish(&file)
            .map_err(|e| Error::parquet(poisoned, e))?;
        let mut hasher = Sha256::new();
        let (mut residual, mut written) = (self.residual.as_slice(), 0u64);
        let mut buffer = vec![0u8; 1 << 16];
        for piece in &self.pieces {
            match *piece {
                Piece::Bytes(n) => {
                    let Some((bytes, rest)) = residual.split_at_checked(n as usize) else {
                        return Ok(false);
                    };
                    hasher.update(bytes);
                    out.write_all(bytes).map_err(|e| Error::io(poisoned, e))?;
                    residual = rest;
                    written += n;
                }
                Piece::Chunk { row_group, column, length } => {
                    let Some(chunk) =
                        metadata.row_groups().get(row_group).and_then(|g| g.columns().get(column))
                    else {
                        return Ok(false);
                    };
                    let range = chunk_range(chunk);
                    if range.end - range.start != length {
                        return Ok(false);
                    }
                    file.seek(SeekFrom::Start(range.start)).map_err(|e| Error::io(poisoned, e))?;
                    let mut left = length;
                    while left > 0 {
                        let take = left.min(buffer.len() as u64) as usize;
                        file.read_exact(&mut buffer[..take]).map_err(|e| Error::io(poisoned, e))?;
                        hasher.update(&buffer[..take]);
                        out.write_all(&buffer[..take]).map_err(|e| Error::io(poisoned, e))?;
                        left -= take as u64;
                    }
                    written += length;
                }
            }
        }
        Ok(written == self.length && residual.is_empty() && hex(&hasher.finalize()) == self.sha256)
    }
}

fn schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("shard", DataType::Utf8, false),
        Field::new("length", DataType::UInt64, false),
        Field::new("sha256", DataType::Utf8, false),
        Field::new("pieces", DataType::Utf8, false),
        Field::new("residual", DataType::LargeBinary, false),
    ]))
}

/// Writes one record as a part file (merged into the companion file by [`merge_parts`]).
pub fn write_part(record: &Originals, path: &Path) -> Result<()> {
    let pieces = serde_json::to_string(&record.pieces).expect("pieces serialise");
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec![record.shard.as_str()])),
        Arc::new(UInt64Array::from(vec![record.length])),
        Arc::new(StringArray::from(vec![record.sha256.as_str()])),
        Arc::new(StringArray::from(vec![pieces.as_str()])),
        Arc::new(LargeBinaryArray::from(vec![record.residual.as_slice()])),
    ];
    let batch = RecordBatch::try_new(schema(), columns)
        .map_err(|e| Error::arrow("building an originals record", e))?;
    let file = File::create(path).map_err(|e| Error::io(path, e))?;
    let mut writer =
        ArrowWriter::try_new(file, schema(), None).map_err(|e| Error::parquet(path, e))?;
    writer.write(&batch).map_err(|e| Error::parquet(path, e))?;
    writer.close().map_err(|e| Error::parquet(path, e))?;
    Ok(())
}

/// Concatenates the part files that exist (in the given order) into `dest`, atomically.
pub fn merge_parts(parts: &[PathBuf], dest: &Path, force: bool) -> Result<()> {
    let temp = super::temp_file_for(dest)?;
    let file = temp.reopen().map_err(|e| Error::io(temp.path(), e))?;
    let mut writer =
        ArrowWriter::try_new(file, schema(), None).map_err(|e| Error::parquet(dest, e))?;
    for part in parts.iter().filter(|p| p.exists()) {
        let mut reader = ShardReader::open(part, DEFAULT_BATCH_ROWS)?;
        while let Some((batch, _)) = reader.next_batch()? {
            writer.write(&batch).map_err(|e| Error::parquet(dest, e))?;
        }
        // Row groups stay small: a residual holds a shard's action column.
        writer.flush().map_err(|e| Error::parquet(dest, e))?;
    }
    writer.close().map_err(|e| Error::parquet(dest, e))?;
    let (_, path) = temp.keep().map_err(|e| Error::io(dest, e.error))?;
    super::replace_path(&path, dest, force)
}

/// Reads a companion file, by shard; `None` when there is none (an audit of an earlier version).
pub fn read(path: &Path) -> Result<Option<BTreeMap<String, Originals>>> {
    if !path.exists() {
        return Ok(None);
    }
    let mut reader = ShardReader::open(path, 64)?;
    let mut by_shard = BTreeMap::new();
    let bad = |what: &str| Error::file(path, format!("not an originals file: {what}"));
    while let Some((batch, first_row)) = reader.next_batch()? {
        let place = crate::io::columns::BatchPlace { path, first_row };
        let shard = column_of(&batch, "shard", place)?
            .as_string_opt::<i32>()
            .ok_or_else(|| bad("'shard' is not a string column"))?
            .clone();
        let length = column_of(&batch, "length", place)?
            .as_primitive_opt::<UInt64Type>()
            .ok_or_else(|| bad("'length' is not uint64"))?
            .clone();
        let sha = column_of(&batch, "sha256", place)?
            .as_string_opt::<i32>()
            .ok_or_else(|| bad("'sha256' is not a string column"))?
            .clone();
        let pieces = column_of(&batch, "pieces", place)?
            .as_string_opt::<i32>()
            .ok_or_else(|| bad("'pieces' is not a string column"))?
            .clone();
        let residual = column_of(&batch, "residual", place)?
            .as_binary_opt::<i64>()
            .ok_or_else(|| bad("'residual' is not large_binary"))?
            .clone();
        for i in 0..batch.num_rows() {
            if residual.is_null(i) {
                return Err(bad("a null residual"));
            }
            let parsed: Vec<Piece> = serde_json::from_str(pieces.value(i))
                .map_err(|e| bad(&format!("row {}: {e}", first_row + i as u64)))?;
            let record = Originals {
                shard: shard.value(i).to_string(),
                length: length.value(i),
                sha256: sha.value(i).to_string(),
                pieces: parsed,
                residual: residual.value(i).to_vec(),
            };
            by_shard.insert(record.shard.clone(), record);
        }
    }
    Ok(Some(by_shard))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_companion_of_an_audit_file_sits_beside_it() {
        assert_eq!(
            companion_of(Path::new("out/a-audit.parquet")),
            PathBuf::from("out/a-audit.originals.parquet")
        );
        assert_eq!(companion_of(Path::new("audit")), PathBuf::from("audit.originals.parquet"));
    }
}
