//! Writing outputs so that they appear whole or not at all, in the input's own format.
//!
//! Everything is first written under a temporary name next to its destination and renamed
//! into place only when complete; an existing destination is replaced only with `--force`.

use std::path::{Path, PathBuf};

use tempfile::{NamedTempFile, TempDir};

use crate::error::{Error, Result};
use crate::io::reader::Shard;

mod check;
pub mod originals;
pub(crate) mod shard_writer;
pub mod trajectory_rows;

pub use check::{ExpectedRows, check_written};
pub use shard_writer::{LayoutWriter, leaves_of};

/// Key of the provenance entry in the Parquet key-value metadata.
pub const PROVENANCE_KEY: &str = "sapa.provenance";

/// Readies a destination: removes what dead runs left beside it, then checks it
/// ([`check_destination`]). Every command that writes a dataset or an audit file starts here.
pub fn prepare_destination(input: &Path, output: &Path, force: bool) -> Result<()> {
    remove_stale_temporaries(parent_of(output));
    check_destination(input, output, force)
}

fn parent_of(path: &Path) -> &Path {
    path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."))
}

/// Our temporaries carry the process id of their run: `.sapa-PID-*.tmp` (a file being written),
/// `.sapa-staging-PID-*` (a directory being assembled), `.sapa-old-PID-NAME` (NAME moved aside by
/// `--force` while the new one is renamed into place); `.sapa-lock-NAME` holds it in its content.
fn temporary_owner(name: &str) -> Option<(u32, Option<&str>)> {
    let rest = name.strip_prefix(".sapa-")?;
    let (rest, aside) = match rest.strip_prefix("old-") {
        Some(rest) => (rest, true),
        None => (rest.strip_prefix("staging-").unwrap_or(rest), false),
    };
    let (pid, tail) = rest.split_once('-')?;
    let pid = pid.parse().ok()?;
    Some((pid, aside.then_some(tail)))
}

/// Whether process `pid` is still running (where that cannot be told, it is taken to be).
fn is_alive(pid: u32) -> bool {
    let proc = Path::new("/proc");
    !proc.join("self").exists() || proc.join(pid.to_string()).exists()
}

/// Removes the temporaries that runs which are no longer alive (SIGKILL, a second signal, a
/// power cut) left in `dir`; a live run's are never touched. A `.sapa-old-PID-NAME` whose NAME is
/// missing is the only copy of NAME (the run died between its two renames) and is put back.
pub fn remove_stale_temporaries(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with(LOCK_PREFIX) {
            if lock_holder(&entry.path()).is_some_and(|pid| !is_alive(pid)) {
                let _ = std::fs::remove_file(entry.path());
            }
            continue;
        }
        let Some((pid, aside_of)) = temporary_owner(&name) else { continue };
        if pid == std::process::id() || is_alive(pid) {
            continue;
        }
        let path = entry.path();
        let result = match aside_of {
            Some(original) if !dir.join(original).exists() => {
                std::fs::rename(&path, dir.join(original))
            }
            _ if path.is_dir() => std::fs::remove_dir_all(&path),
            _ => std::fs::remove_file(&path),
        };
        match result {
            Ok(()) => {
                tracing::info!(path = %path.display(), pid, "removed what a run that is gone left behind")
            }
            Err(e) => {
                tracing::warn!(path = %path.display(), "cannot remove a dead run's temporary: {e}")
            }
        }
    }
}

/// Refuses OUT == IN (or OUT inside IN for directories) and an existing OUT without `--force`.
pub fn check_destination(input: &Path, output: &Path, force: bool) -> Result<()> {
    let canonical_in = std::fs::canonicalize(input).ok();
    let canonical_out = std::fs::canonicalize(output).ok();
    if canonical_in.is_some() && canonical_in == canonical_out {
        return Err(Error::file(
            output,
            "is the input; choose a different output path (inputs are never modified)",
        ));
    }
    if let (Some(i), Some(parent)) = (
        &canonical_in,
        output.parent().and_then(|p| {
            std::fs::canonicalize(if p.as_os_str().is_empty() { Path::new(".") } else { p }).ok()
        }),
    ) && i.is_dir()
        && parent.starts_with(i)
    {
        return Err(Error::file(
            output,
            "lies inside the input directory; choose a path outside it",
        ));
    }
    if output.exists() && !force {
        return Err(Error::file(output, "already exists; pass --force to replace it"));
    }
    Ok(())
}

/// A run's outputs while they are written (the filter's and `restore`'s alike). A file input's
/// one output is a hidden temporary beside OUT, renamed onto OUT when its shard is done; a
/// directory input's shards go into a staging directory beside OUT, which replaces OUT once
/// every shard is done. Scratch files (audit parts) live in the staging directory. Dropped
/// without [`StagedOutput::commit`], it leaves nothing behind.
pub struct StagedOutput {
    out: PathBuf,
    /// A directory input's permissions, which OUT takes when it is put in place.
    input_permissions: Option<std::fs::Permissions>,
    single_file: bool,
    staging: TempDir,
    force: bool,
    /// Held until the output is in place (or the run failed): released last.
    _lock: DestinationLock,
}

impl StagedOutput {
    /// Checks the destination (see [`check_destination`]), takes its lock and creates the
    /// staging directory.
    pub fn new(input: &Path, out: &Path, force: bool) -> Result<Self> {
        check_destination(input, out, force)?;
        let parent = parent_of(out);
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        let lock = DestinationLock::acquire(out)?;
        let prefix = format!(".sapa-staging-{}-", std::process::id());
        let staging = tempfile::Builder::new()
            .prefix(&prefix)
            .tempdir_in(parent)
            .map_err(|e| Error::io(parent, e))?;
        let input_permissions = input
            .is_dir()
            .then(|| std::fs::metadata(input).map(|m| m.permissions()).ok())
            .flatten();
        Ok(StagedOutput {
            out: out.to_path_buf(),
            input_permissions,
            single_file: input.is_file(),
            staging,
            force,
            _lock: lock,
        })
    }

    /// Where a shard's output is written ([`LayoutWriter::create`] puts its temporary beside it).
    pub fn dest(&self, shard: &Shard) -> PathBuf {
        if self.single_file { self.out.clone() } else { self.staging.path().join(&shard.relative) }
    }

    /// A scratch file that goes away with the staging directory.
    pub fn scratch(&self, name: &str) -> PathBuf {
        self.staging.path().join(name)
    }

    /// Finishes one written shard: into the staging directory at once (so a dataset of many
    /// shards never holds many files open), or, for a file input, hands it back to be put onto
    /// OUT itself by [`StagedOutput::commit_file`] when the whole run has succeeded.
    pub fn finish_shard(
        &self,
        writer: LayoutWriter,
        shard: &Shard,
    ) -> Result<Option<LayoutWriter>> {
        if self.single_file {
            return Ok(Some(writer));
        }
        let dest = self.dest(shard);
        if let Some(parent) = dest.parent() {
            std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        writer.finish_into(&dest).map(|_| None)
    }

    /// Finishes a shard written as a plain temporary file ([`temp_file_for`] beside its
    /// [`StagedOutput::dest`]): into the staging directory, or, for a file input, onto OUT.
    pub fn finish_file(&self, temp: NamedTempFile, shard: &Shard) -> Result<()> {
        let dest = self.dest(shard);
        if self.single_file {
            let temp_path = temp.path().to_path_buf();
            let (_, path) = temp.keep().map_err(|e| Error::io(&temp_path, e.error))?;
            return replace_path(&path, &dest, self.force).inspect_err(|_| {
                let _ = std::fs::remove_file(&path);
            });
        }
        if let Some(parent) = dest.parent() {
            std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        temp.persist(&dest).map_err(|e| Error::io(&dest, e.error))?;
        Ok(())
    }

    /// Puts a file input's one output onto OUT.
    pub fn commit_file(&self, writer: LayoutWriter) -> Result<()> {
        writer.commit(&self.out, self.force)
    }

    /// Copies the files of a dataset directory that are not shards (its metadata, videos, ...)
    /// into the staged output, unchanged. A copy, not a hard link: editing OUT's copy must never
    /// change IN.
    pub fn carry_other_files(
        &self,
        input: &Path,
        roles: &crate::io::layout::ColumnRoles,
    ) -> Result<u64> {
        let files = crate::io::reader::list_carried_files(input, roles)?;
        for relative in &files {
            let (from, to) = (input.join(relative), self.staging.path().join(relative));
            if let Some(parent) = to.parent() {
                std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
            }
            std::fs::copy(&from, &to).map_err(|e| Error::io(&from, e))?;
        }
        Ok(files.len() as u64)
    }

    /// A copy of `file`, one file of IN, to be changed in place (Minari's HDF5 file) and put into
    /// OUT by [`StagedOutput::finish_in_place`]: for a file input a temporary beside OUT, else its
    /// place in the staging directory, where IN's other files are carried with it.
    pub fn copy_to_change_in_place(
        &self,
        input: &Path,
        file: &Path,
        roles: &crate::io::layout::ColumnRoles,
    ) -> Result<InPlaceCopy> {
        if self.single_file {
            let temp = temp_file_for(&self.out)?;
            std::fs::copy(file, temp.path()).map_err(|e| Error::io(file, e))?;
            return Ok(InPlaceCopy {
                path: temp.path().to_path_buf(),
                temp: Some(temp),
                source: file.to_path_buf(),
            });
        }
        self.carry_other_files(input, roles)?;
        let relative = file.strip_prefix(input).expect("the file is in IN");
        Ok(InPlaceCopy {
            path: self.scratch(&relative.to_string_lossy()),
            temp: None,
            source: file.to_path_buf(),
        })
    }

    /// Puts a changed [`InPlaceCopy`] where it belongs (a directory's is in staging already).
    pub fn finish_in_place(&self, copy: InPlaceCopy) -> Result<()> {
        match copy.temp {
            Some(temp) => {
                let relative = PathBuf::from(copy.source.file_name().expect("a file"));
                self.finish_file(temp, &Shard { path: copy.source, relative })
            }
            None => Ok(()),
        }
    }

    /// Puts a directory output in place (a file output is in place once its shard finished).
    pub fn commit(self) -> Result<()> {
        if self.single_file {
            return Ok(());
        }
        // The staging directory was created private (0700); OUT gets IN's permissions.
        if let Some(permissions) = self.input_permissions {
            std::fs::set_permissions(self.staging.path(), permissions)
                .map_err(|e| Error::io(self.staging.path(), e))?;
        }
        replace_dir(self.staging, &self.out, self.force)
    }
}

/// See [`StagedOutput::copy_to_change_in_place`].
pub struct InPlaceCopy {
    /// Where to change the copy.
    pub path: PathBuf,
    temp: Option<NamedTempFile>,
    source: PathBuf,
}

/// Keeps two runs from writing the same OUT at once: `.sapa-lock-NAME` beside OUT, created
/// exclusively and holding the writer's process id, removed when the run ends. A lock whose
/// process is gone is taken over; one that cannot be read (being written) counts as held. Known
/// gap: two runs that find the same dead holder at the same instant can both take over.
struct DestinationLock {
    path: PathBuf,
}

impl DestinationLock {
    fn path_for(out: &Path) -> PathBuf {
        let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        parent_of(out).join(format!("{LOCK_PREFIX}{name}"))
    }

    fn acquire(out: &Path) -> Result<Self> {
        let path = Self::path_for(out);
        for _ in 0..2 {
            match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(mut file) => {
                    use std::io::Write;
                    write!(file, "{}", std::process::id()).map_err(|e| Error::io(&path, e))?;
                    return Ok(DestinationLock { path });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => match lock_holder(&path)
                {
                    Some(pid) if !is_alive(pid) => {
                        let _ = std::fs::remove_file(&path);
                    }
                    holder => {
                        let who =
                            holder.map_or_else(String::new, |pid| format!(" (process {pid})"));
                        return Err(Error::file(
                            out,
                            format!(
                                "is being written by another run{who}; nothing written (lock {})",
                                path.display()
                            ),
                        ));
                    }
                },
                Err(e) => return Err(Error::io(&path, e)),
            }
        }
        Err(Error::file(
            out,
            format!("is being written by another run; nothing written (lock {})", path.display()),
        ))
    }
}

impl Drop for DestinationLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

const LOCK_PREFIX: &str = ".sapa-lock-";

/// The process id a lock file names, if it can be read.
fn lock_holder(path: &Path) -> Option<u32> {
    std::fs::read_to_string(path).ok()?.trim().parse().ok()
}

/// Moves a finished staging directory to `out`, replacing an existing one (only with `force`).
pub fn replace_dir(staging: TempDir, out: &Path, force: bool) -> Result<()> {
    let staged = staging.keep();
    let result = replace_path(&staged, out, force);
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&staged);
    }
    result
}

/// Renames `from` to `to`. An existing `to` is moved aside first and removed after the rename,
/// so a failure never leaves neither.
pub fn replace_path(from: &Path, to: &Path, force: bool) -> Result<()> {
    if to.exists() {
        if !force {
            return Err(Error::file(to, "already exists; pass --force to replace it"));
        }
        let aside = sibling(to, ".sapa-old-");
        std::fs::rename(to, &aside).map_err(|e| Error::io(to, e))?;
        std::fs::rename(from, to).map_err(|e| {
            let _ = std::fs::rename(&aside, to);
            Error::io(to, e)
        })?;
        let removed = if aside.is_dir() {
            std::fs::remove_dir_all(&aside)
        } else {
            std::fs::remove_file(&aside)
        };
        removed.map_err(|e| Error::io(&aside, e))
    } else {
        std::fs::rename(from, to).map_err(|e| Error::io(to, e))
    }
}

fn sibling(path: &Path, prefix: &str) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!("{prefix}{}-{name}", std::process::id()))
}

/// Gives `to` the permissions of `from` (an output shard those of its input: temporaries are
/// created private, 0600). Call it after opening `to` for writing: `from` may be read-only.
pub fn copy_permissions(from: &Path, to: &Path) -> Result<()> {
    let permissions = std::fs::metadata(from).map_err(|e| Error::io(from, e))?.permissions();
    std::fs::set_permissions(to, permissions).map_err(|e| Error::io(to, e))
}

/// A temporary file next to `dest` (hidden, so directory readers skip it).
pub fn temp_file_for(dest: &Path) -> Result<NamedTempFile> {
    let dir = parent_of(dest);
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let prefix = format!(".sapa-{}-", std::process::id());
    tempfile::Builder::new()
        .prefix(&prefix)
        .suffix(".tmp")
        .tempfile_in(dir)
        .map_err(|e| Error::io(dir, e))
}

/// Writes a small table (a report's side file) to `path` as one Parquet file, atomically.
pub fn write_table(path: &Path, batch: &arrow::array::RecordBatch, force: bool) -> Result<()> {
    let temp = temp_file_for(path)?;
    let file = temp.reopen().map_err(|e| Error::io(temp.path(), e))?;
    let mut writer = parquet::arrow::ArrowWriter::try_new(file, batch.schema(), None)
        .map_err(|e| Error::parquet(path, e))?;
    writer.write(batch).map_err(|e| Error::parquet(path, e))?;
    writer.close().map_err(|e| Error::parquet(path, e))?;
    let (_, kept) = temp.keep().map_err(|e| Error::io(path, e.error))?;
    replace_path(&kept, path, force).inspect_err(|_| {
        let _ = std::fs::remove_file(&kept);
    })
}
