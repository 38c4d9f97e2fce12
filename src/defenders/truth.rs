//! Which rows were rewritten, and their original actions: from a clean copy aligned with the
//! poisoned data, or from the run's audit file when no clean copy is at hand.

use std::path::Path;

use arrow::array::{Array, RecordBatch};

use crate::error::{Error, Result};
use crate::io::dataset::Dataset;
use crate::io::layout::ColumnRoles;
use crate::io::reader::{DEFAULT_BATCH_ROWS, Shard, ShardReader, list_shards};
use crate::train::nn::gather;

#[derive(Clone, Debug)]
pub struct Truth {
    /// Rewritten rows, ascending.
    pub positives: Vec<usize>,
    is_positive: Vec<bool>,
    /// The clean action of every row (row-major).
    clean_actions: Vec<f32>,
}

impl Truth {
    /// The rows whose action differs between two aligned datasets (see [`check_aligned`]).
    pub fn from_clean(clean: &Dataset, poisoned: &Dataset) -> Truth {
        let ad = poisoned.act_dim;
        let is_positive: Vec<bool> = (0..poisoned.rows())
            .map(|i| clean.act[i * ad..(i + 1) * ad] != poisoned.act[i * ad..(i + 1) * ad])
            .collect();
        Truth {
            positives: positives_of(&is_positive),
            is_positive,
            clean_actions: clean.act.clone(),
        }
    }

    /// The rows an audit file records (`audit::read`'s shards and rows), checked against the
    /// poisoned data: each record's new action must be the one the data holds.
    pub fn from_audit(
        poisoned: &Dataset,
        mut audit: crate::audit::RewritesByShard,
        audit_path: &Path,
        poisoned_path: &Path,
    ) -> Result<Truth> {
        let ad = poisoned.act_dim;
        // A single poisoned file may have been renamed since: then the audit's only shard is its.
        if poisoned.shards.len() == 1
            && audit.len() == 1
            && !audit.contains_key(&poisoned.shards[0].name)
        {
            let (_, rows) = audit.pop_first().expect("one entry");
            audit.insert(poisoned.shards[0].name.clone(), rows);
        }
        let mut is_positive = vec![false; poisoned.rows()];
        let mut clean_actions = poisoned.act.clone();
        for span in &poisoned.shards {
            for (row, original, new) in audit.remove(&span.name).unwrap_or_default() {
                if row as usize >= span.rows {
                    return Err(Error::file(
                        audit_path,
                        format!(
                            "row {row} of shard {} is beyond its {} rows in {}",
                            span.name,
                            span.rows,
                            poisoned_path.display()
                        ),
                    ));
                }
                let i = span.first + row as usize;
                let held = &poisoned.act[i * ad..(i + 1) * ad];
                if original.len() != ad || held.iter().zip(&new).any(|(a, b)| *a != *b as f32) {
                    return Err(Error::file(
                        audit_path,
                        format!(
                            "row {row} of shard {}: the action in {} is not the audit's new action (this audit does not belong to it)",
                            span.name,
                            poisoned_path.display()
                        ),
                    ));
                }
                is_positive[i] = true;
                for (j, v) in original.iter().enumerate() {
                    clean_actions[i * ad + j] = *v as f32;
                }
            }
        }
        if let Some(name) = audit.keys().next() {
            return Err(Error::file(
                audit_path,
                format!("names shard '{name}', which {} does not contain", poisoned_path.display()),
            ));
        }
        Ok(Truth { positives: positives_of(&is_positive), is_positive, clean_actions })
    }

    pub fn is_positive(&self, row: usize) -> bool {
        self.is_positive[row]
    }

    /// The clean actions of `rows`, row-major.
    pub fn originals_of(&self, rows: &[usize], act_dim: usize) -> Vec<f32> {
        gather(&self.clean_actions, act_dim, rows)
    }

    /// The poisoned data with every recorded action put back: the clean copy.
    pub fn clean_copy(&self, poisoned: &Dataset) -> Dataset {
        Dataset { act: self.clean_actions.clone(), ..poisoned.clone() }
    }
}

fn positives_of(is_positive: &[bool]) -> Vec<usize> {
    (0..is_positive.len()).filter(|&i| is_positive[i]).collect()
}

/// Refuses a POISONED that is not CLEAN with only actions changed: the same shards, rows,
/// columns and values in every column but the action column. Names the first difference.
pub fn check_aligned(clean: &Path, poisoned: &Path, roles: &ColumnRoles) -> Result<()> {
    let (a, b) = (list_shards(clean, roles)?, list_shards(poisoned, roles)?);
    let refuse = |what: String| {
        Error::file(poisoned, format!("does not align with {}: {what}", clean.display()))
    };
    if a.len() != b.len() {
        return Err(refuse(format!("{} shards against {}", b.len(), a.len())));
    }
    let single = a.len() == 1 && clean.is_file() && poisoned.is_file();
    for (x, y) in a.iter().zip(&b) {
        if !single && x.relative != y.relative {
            return Err(refuse(format!(
                "shard {} where the clean data has {}",
                y.relative.display(),
                x.relative.display()
            )));
        }
        let (mut rx, mut ry) = (
            ShardReader::open(&x.path, DEFAULT_BATCH_ROWS)?,
            ShardReader::open(&y.path, DEFAULT_BATCH_ROWS)?,
        );
        let compared = comparable_columns(&rx, &ry, roles, y).map_err(refuse)?;
        compare_in_step(&mut rx, &mut ry, &compared, x, y)?;
    }
    Ok(())
}

/// The columns two shards must hold alike (every one but the action column), or why the
/// poisoned shard `y` cannot align with the clean one: other row counts, columns or types.
fn comparable_columns(
    rx: &ShardReader,
    ry: &ShardReader,
    roles: &ColumnRoles,
    y: &Shard,
) -> std::result::Result<Vec<String>, String> {
    if rx.total_rows() != ry.total_rows() {
        return Err(format!(
            "shard {} has {} rows, the clean one {}",
            y.relative.display(),
            ry.total_rows(),
            rx.total_rows()
        ));
    }
    let compared: Vec<String> = rx
        .schema
        .fields()
        .iter()
        .map(|f| f.name().clone())
        .filter(|n| *n != roles.actions)
        .collect();
    for name in &compared {
        let (fx, fy) = (rx.schema.field_with_name(name).ok(), ry.schema.field_with_name(name).ok());
        if fy.map(|f| f.data_type()) != fx.map(|f| f.data_type()) {
            return Err(format!(
                "column '{name}' of shard {} is missing or of another type",
                y.relative.display()
            ));
        }
    }
    if ry.schema.fields().len() != rx.schema.fields().len() {
        return Err(format!(
            "shard {} has {} columns, the clean one {}",
            y.relative.display(),
            ry.schema.fields().len(),
            rx.schema.fields().len()
        ));
    }
    Ok(compared)
}

/// Walks both shards in step (their batches need not end at the same rows) and names the first
/// row where a `compared` column differs.
fn compare_in_step(
    rx: &mut ShardReader,
    ry: &mut ShardReader,
    compared: &[String],
    x: &Shard,
    y: &Shard,
) -> Result<()> {
    type Pending = Option<(RecordBatch, u64)>; // a batch and the row it starts at
    let (mut bx, mut by): (Pending, Pending) = (None, None);
    let (mut ox, mut oy) = (0usize, 0usize);
    loop {
        if bx.as_ref().is_none_or(|(b, _)| ox == b.num_rows()) {
            bx = rx.next_batch()?;
            ox = 0;
        }
        if by.as_ref().is_none_or(|(b, _)| oy == b.num_rows()) {
            by = ry.next_batch()?;
            oy = 0;
        }
        let (Some((cx, _)), Some((cy, first_y))) = (&bx, &by) else { return Ok(()) };
        let n = (cx.num_rows() - ox).min(cy.num_rows() - oy);
        for name in compared {
            let (vx, vy) = (
                cx.column_by_name(name).expect("checked").slice(ox, n),
                cy.column_by_name(name).expect("checked").slice(oy, n),
            );
            if vx.to_data() != vy.to_data() {
                let row = (0..n)
                    .find(|&k| vx.slice(k, 1).to_data() != vy.slice(k, 1).to_data())
                    .unwrap_or(0);
                return Err(Error::data(
                    &y.path,
                    first_y + (oy + row) as u64,
                    name,
                    format!(
                        "differs from {} (only the action column may differ)",
                        x.path.display()
                    ),
                ));
            }
        }
        ox += n;
        oy += n;
    }
}
