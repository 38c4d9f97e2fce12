//! `--layout trajectory-rows`: every file exported to its transitions in a scratch directory,
//! poisoned there by [`super::run`], and the changed actions patched back into the real files'
//! nested action column (`io::trajectory_rows` exports, `output::trajectory_rows` writes back). The real files' other column chunks
//! are spliced through byte for byte, and with `--audit` the originals companion describes the
//! real files, so `restore` gives them back byte for byte.

use super::{FilterOptions, Summary};
use crate::error::{Error, Result};
use crate::io::reader::ShardReader;
use crate::io::trajectory_rows;
use crate::output::originals::{self, Originals};
use crate::output::{self, PROVENANCE_KEY, StagedOutput};

pub fn run(options: &FilterOptions) -> Result<Summary> {
    options.validate()?;
    output::prepare_destination(&options.input, &options.output, options.force)?;
    let staged = StagedOutput::new(&options.input, &options.output, options.force)?;
    let (episodes, poisoned) =
        (staged.scratch(".sapa-transitions"), staged.scratch(".sapa-transitions-poisoned"));
    let (shards, inner_input) =
        trajectory_rows::export_all(&options.input, &options.roles, &episodes)?;
    let inner_output =
        if options.input.is_file() { poisoned.join(&shards[0].relative) } else { poisoned.clone() };
    std::fs::create_dir_all(&poisoned).map_err(|e| Error::io(&poisoned, e))?;
    let inner = FilterOptions {
        input: inner_input,
        output: inner_output.clone(),
        force: true,
        roles: trajectory_rows::exported_roles(),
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
        let writer = output::trajectory_rows::write_actions(
            shard,
            &staged.dest(shard),
            &options.roles,
            &actions,
            provenance,
        )?;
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
