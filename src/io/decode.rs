//! Opening a shard for the filter and decoding its record batches: every check that names the
//! file, row and column of bad input happens here, before any model sees the data.

use std::path::Path;

use arrow::array::RecordBatch;

use super::columns::{self, BatchPlace};
use super::layout::ColumnRoles;
use super::reader::{Segmenter, Segments, ShardReader, column_of};
use crate::error::{Error, Result};

/// Opens `path` and checks that it has the observation and action columns and a way to tell
/// trajectories apart; returns the reader and the segmenter for its rows.
pub fn open_checked(
    path: &Path,
    roles: &ColumnRoles,
    batch_size: usize,
) -> Result<(ShardReader, Segmenter)> {
    let reader = ShardReader::open(path, batch_size)?;
    for column in [&roles.observations, &roles.actions] {
        if reader.schema.column_with_name(column).is_none() {
            return Err(Error::file(
                path,
                format!("has no column '{column}' (see --layout and the column flags)"),
            ));
        }
    }
    let boundaries = roles
        .boundaries(&reader.schema, path, reader.total_rows())
        .ok_or_else(|| missing_boundaries(path, roles))?;
    Ok((reader, Segmenter::new(boundaries)))
}

/// The error for a file whose trajectories cannot be told apart.
pub fn missing_boundaries(path: &Path, roles: &ColumnRoles) -> Error {
    Error::file(
        path,
        format!(
            "has neither a trajectory id column '{}' nor end markers ({})",
            roles.episode,
            roles.ends.join(", ")
        ),
    )
}

/// One record batch with its vectors decoded and its rows assigned to trajectories.
pub struct DecodedBatch {
    pub batch: RecordBatch,
    /// File row number of the batch's first row.
    pub first_row: u64,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub segments: Segments,
}

/// Decodes the batches of one shard in order (the segmenter carries trajectories across them).
pub struct BatchDecoder<'a> {
    pub path: &'a Path,
    pub roles: &'a ColumnRoles,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub segmenter: Segmenter,
}

impl BatchDecoder<'_> {
    pub fn decode(&mut self, batch: RecordBatch, first_row: u64) -> Result<DecodedBatch> {
        let place = BatchPlace { path: self.path, first_row };
        let (observations, actions) = (&self.roles.observations, &self.roles.actions);
        let (obs, _) = columns::vectors(
            column_of(&batch, observations, place)?,
            observations,
            Some(self.obs_dim),
            place,
        )?;
        let (act, _) = columns::vectors(
            column_of(&batch, actions, place)?,
            actions,
            Some(self.act_dim),
            place,
        )?;
        let segments = self.segmenter.assign(&batch, place)?;
        Ok(DecodedBatch { batch, first_row, obs, act, segments })
    }
}
