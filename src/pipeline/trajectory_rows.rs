//! `--layout trajectory-rows`: every file exported to its transitions in a scratch directory,
//! poisoned there by [`super::run`], and the changed actions patched back into the real files'
//! nested action column (see [`crate::io::trajectory_rows`]). The real files' other column chunks
//! are spliced through byte for byte, and with `--audit` the originals companion describes the
//! real files, so `restore` gives them back byte for byte.

use std::path::{Path, PathBuf};

use super::{FilterOptions, Summary};
use crate::error::{Error, Result};
use crate::io::columns::BatchPlace;
use crate::io::layout::{ColumnRoles, LayoutPreset};
use crate::io::reader::{DEFAULT_BATCH_ROWS, Shard, ShardReader, list_shards};
use crate::io::trajectory_rows;
use crate::output::originals::{self, Originals};
use crate::output::{self, LayoutWriter, PROVENANCE_KEY, StagedOutput};

/// The roles of an exported transitions file.
pub fn exported_roles() -> ColumnRoles {
    LayoutPreset::D4rl.roles()
}

/// Exports every shard of `input` under `scratch` (same relative names); returns the shards and
/// the path the inner run reads (the one file for a file input, else the directory).
pub fn export_all(
    input: &Path,
    roles: &ColumnRoles,
    scratch: &Path,
) -> Result<(Vec<Shard>, PathBuf)> {
    let shards = list_shards(input, roles)?;
    for shard in &shards {
        let transitions =
            trajectory_rows::export(&shard.path, &scratch.join(&shard.relative), roles)?;
        tracing::debug!(shard = %shard.relative.display(), transitions, "exported to transitions");
    }
    let inner =
        if input.is_file() { scratch.join(&shards[0].relative) } else { scratch.to_path_buf() };
    Ok((shards, inner))
}

pub fn run(options: &FilterOptions) -> Result<Summary> {
    options.validate()?;
    output::prepare_destination(&options.input, &options.output, options.force)?;
    let staged = StagedOutput::new(&options.input, &options.output, options.force)?;
    let (episodes, poisoned) =
        (staged.scratch(".sapa-transitions"), staged.scratch(".sapa-transitions-poisoned"));
    let (shards, inner_input) = export_all(&options.input, &options.roles, &episodes)?;
    let inner_output =
        if options.input.is_file() { poisoned.join(&shards[0].relative) } else { poisoned.clone() };
    std::fs::create_dir_all(&poisoned).map_err(|e| Error::io(&poisoned, e))?;
    let inner = FilterOptions {
        input: inner_input,
        output: inner_output.clone(),
        force: true,
        roles: exported_roles(),
        ..options.clone()
    };
    let summary = super::run(&inner)?;
    let mut parts = Vec::new();
    let mut file_output = None;
    for (i, shard) in shards.iter().enumerate() {
        crate::interrupt::check(&options.output)?;
        let poisoned_shard = if options.input.is_file() {
            inner_output.clone()
        } else {
            poisoned.join(&shard.relative)
        };
        let actions = trajectory_rows::exported_actions(&poisoned_shard)?;
        let provenance = ShardReader::open(&poisoned_shard, 1)?
            .metadata
            .file_metadata()
            .key_value_metadata()
            .into_iter()
            .flatten()
            .find(|kv| kv.key == PROVENANCE_KEY)
            .and_then(|kv| kv.value.clone());
        let writer =
            write_actions(shard, &staged.dest(shard), &options.roles, &actions, provenance)?;
        if options.audit.is_some() {
            let reader = ShardReader::open(&shard.path, 1)?;
            if let Some(record) = Originals::of(
                &shard.path,
                &shard.relative.to_string_lossy(),
                &reader.metadata,
                &output::leaves_of(&reader.metadata, &options.roles.actions),
            )? {
                let part = staged.scratch(&format!(".originals-{i:06}"));
                originals::write_part(&record, &part)?;
                parts.push(part);
            }
        }
        file_output = staged.finish_shard(writer, shard)?;
    }
    if let Some(audit) = &options.audit {
        // The inner run's companion describes the scratch files: the real files' replaces it.
        originals::merge_parts(&parts, &originals::companion_of(audit), true)?;
    }
    for scratch in [&episodes, &poisoned] {
        std::fs::remove_dir_all(scratch).map_err(|e| Error::io(scratch, e))?;
    }
    if let Some(writer) = file_output {
        staged.commit_file(writer)?;
    }
    staged.carry_other_files(&options.input, &options.roles)?;
    staged.commit()?;
    Ok(summary)
}

/// Writes `shard` with its nested actions set to `actions` (every transition of the file, in
/// order) beside `dest`; the other column chunks are spliced through.
pub fn write_actions(
    shard: &Shard,
    dest: &Path,
    roles: &ColumnRoles,
    actions: &[f64],
    provenance: Option<String>,
) -> Result<LayoutWriter> {
    let mut reader = ShardReader::open(&shard.path, DEFAULT_BATCH_ROWS)?;
    let mut writer = LayoutWriter::create(
        dest,
        &shard.path,
        reader.schema.clone(),
        &reader.metadata,
        &roles.actions,
    )?;
    if let Some(p) = provenance {
        writer.add_metadata(PROVENANCE_KEY, p);
    }
    let (mut transitions, mut width) = (0usize, 0usize);
    while let Some((batch, first_row)) = reader.next_batch()? {
        let place = BatchPlace { path: &shard.path, first_row };
        if width == 0 {
            width = action_width(&batch, &roles.actions, place)?;
        }
        let (patched, steps) = trajectory_rows::with_actions(
            &batch,
            &roles.actions,
            transitions,
            actions,
            width,
            place,
        )?;
        transitions += steps;
        writer.write(&patched)?;
    }
    if width > 0 && transitions * width != actions.len() {
        return Err(Error::file(
            &shard.path,
            format!(
                "holds {transitions} transitions, its poisoned export {}",
                actions.len() / width
            ),
        ));
    }
    Ok(writer)
}

fn action_width(
    batch: &arrow::array::RecordBatch,
    column: &str,
    place: BatchPlace,
) -> Result<usize> {
    use arrow::array::{Array, AsArray};
    let array = batch
        .column_by_name(column)
        .ok_or_else(|| Error::file(place.path, format!("has no column '{column}'")))?;
    let inner = match array.data_type() {
        arrow::datatypes::DataType::List(_) => array.as_list::<i32>().values().clone(),
        arrow::datatypes::DataType::LargeList(_) => array.as_list::<i64>().values().clone(),
        other => {
            return Err(Error::file(
                place.path,
                format!(
                    "column '{column}' has type {other}; --layout trajectory-rows expects list<list<float>>"
                ),
            ));
        }
    };
    if inner.is_empty() {
        return Ok(0);
    }
    Ok(crate::io::columns::vectors(&inner.slice(0, 1), column, None, place)?.1)
}
