//! Outputs that are never half-written and never lost.
//!
//! - [`AtomicFile`]: a file is written as `.NAME.partial-PID` beside its destination and
//!   renamed into place when complete.
//! - [`OutputDir`]: a run directory is staged as `.NAME.partial-PID` from the *start* of
//!   the work (so a destination that cannot be written fails in milliseconds, not after
//!   hours of training), and swapped into place when the run ends. On Linux the swap is
//!   one `renameat2(RENAME_EXCHANGE)`: at every instant `NAME` holds the old run or the
//!   new one. Where the file system cannot exchange, the old run is renamed aside
//!   (`.NAME.old-PID`) first and restored at the next start if a kill came in between.
//! - Only directories that bkde wrote are ever replaced: they carry the marker file
//!   [`RUN_MARKER`] with the format, the run's status and every file the run wrote. A
//!   directory holding anything else — a user's notes, a prediction written into it,
//!   another run inside it — is not replaced: the error names what is there. A failed run
//!   never replaces a complete one: it goes beside it, as `NAME.failed`.
//! - Staging paths are registered while they exist: [`remove_staged`] (the CLI's SIGINT /
//!   SIGTERM handler) removes them, and a later run of the same destination removes those
//!   of processes that are no longer alive.

use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Marker file of a run directory written by bkde.
pub const RUN_MARKER: &str = ".bkde-run";

/// Format tag inside [`RUN_MARKER`].
pub const RUN_FORMAT: &str = "bkde-run-1";

/// Test hook (feature `fault-injection`, which only the test build enables): a
/// comma-separated list of fault points (`kill-before-commit`, `kill-after-aside`,
/// `interrupt-between-outputs` (a SIGINT between two files of one commit),
/// `kill-after-exchange`, `no-exchange`). At a `kill-*` point the process sends itself
/// SIGKILL, exactly as an external kill would land there; `no-exchange` takes the
/// rename-aside path where the exchange would work. Used by `tests/cli.rs`.
pub const FAULT_ENV: &str = "BKDE_TEST_FAULT";

/// How a run ended, as the marker file records it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RunStatus {
    Complete,
    Failed,
}

/// The contents of [`RUN_MARKER`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunMarker {
    pub format: String,
    /// The command that wrote the directory (`run`, `edmd`).
    pub command: String,
    pub status: RunStatus,
    /// bkde's version.
    pub version: String,
    /// Every file the run wrote, relative to its directory (`/`-separated, sorted). A
    /// marker without the list (written by hand) vouches for no file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub files: Option<Vec<String>>,
}

impl RunMarker {
    /// Reads `dir`'s marker; `Ok(None)` when it has none.
    pub fn read(dir: &Path) -> Result<Option<Self>> {
        let path = dir.join(RUN_MARKER);
        if !path.is_file() {
            return Ok(None);
        }
        let text = fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let marker: RunMarker = serde_json::from_str(&text).map_err(|e| Error::File {
            path: path.clone(),
            message: format!("not a bkde run marker ({e})"),
        })?;
        if marker.format != RUN_FORMAT {
            return Err(Error::File {
                path,
                message: format!(
                    "run marker format `{}` (this bkde writes `{RUN_FORMAT}`)",
                    marker.format
                ),
            });
        }
        Ok(Some(marker))
    }
}

/// What the process has on disk that an interrupt must remove or report, under one lock.
#[derive(Default)]
struct Registry {
    /// Staging files and directories: unfinished outputs.
    staged: Vec<PathBuf>,
    /// Previous runs being removed after their replacement landed (the exchanged staging
    /// path, or the aside directory): removed on an interrupt, but not unfinished work.
    leftovers: Vec<PathBuf>,
    /// Run directories this process committed.
    landed: Vec<PathBuf>,
}

static REGISTRY: Mutex<Registry> = Mutex::new(Registry {
    staged: Vec::new(),
    leftovers: Vec::new(),
    landed: Vec::new(),
});

fn registry() -> MutexGuard<'static, Registry> {
    REGISTRY.lock().unwrap_or_else(|e| e.into_inner())
}

fn register(path: &Path) {
    registry().staged.push(path.to_path_buf());
}

fn unregister(path: &Path) {
    registry().staged.retain(|p| p != path);
}

/// What an interrupt found ([`remove_staged`]).
#[derive(Debug)]
pub struct Interrupted {
    /// Unfinished outputs removed.
    pub unfinished: usize,
    /// Run directories that had landed before the interrupt, complete.
    pub landed: Vec<PathBuf>,
}

/// Removes every staged file and directory of this process, and any previous run still
/// being removed after its replacement landed, and says what there was. For a signal
/// handler: it holds the registry's lock, so it never runs in the middle of a commit's
/// renames (it waits for them), and nothing can be staged after it. The caller is
/// expected to exit right after.
pub fn remove_staged() -> Interrupted {
    let mut reg = registry();
    let unfinished = reg.staged.len();
    let Registry {
        staged, leftovers, ..
    } = &mut *reg;
    for p in staged.drain(..).chain(leftovers.drain(..)) {
        let _ = if p.is_dir() {
            fs::remove_dir_all(&p)
        } else {
            fs::remove_file(&p)
        };
    }
    let landed = reg.landed.clone();
    // The lock is leaked on purpose: a commit that was waiting for it must not go on to
    // rename a directory that was just removed while the process exits.
    std::mem::forget(reg);
    Interrupted { unfinished, landed }
}

#[cfg(feature = "fault-injection")]
fn fault(point: &str) -> bool {
    std::env::var(FAULT_ENV).is_ok_and(|v| v.split(',').any(|p| p.trim() == point))
}

/// Without the test hook no fault point fires.
#[cfg(not(feature = "fault-injection"))]
fn fault(_point: &str) -> bool {
    false
}

/// Dies at `point` when the test hook asks for it.
fn kill_point(point: &str) {
    if fault(point) {
        #[cfg(unix)]
        // SAFETY: raise has no memory-safety preconditions.
        unsafe {
            libc::raise(libc::SIGKILL);
        }
        std::process::abort();
    }
}

/// Interrupts the process (SIGINT to itself, as Ctrl-C would) at `point` when the test
/// hook asks for it, and gives the signal thread time to take it.
fn interrupt_point(point: &str) {
    if fault(point) {
        #[cfg(unix)]
        // SAFETY: kill and getpid have no memory-safety preconditions.
        unsafe {
            libc::kill(libc::getpid(), libc::SIGINT);
        }
        std::thread::sleep(std::time::Duration::from_millis(300));
    }
}

/// Whether process `pid` is alive (unknown counts as alive: nothing of it is removed).
fn pid_alive(pid: u32) -> bool {
    #[cfg(unix)]
    {
        let Ok(pid) = libc::pid_t::try_from(pid) else {
            return true;
        };
        // SAFETY: kill with signal 0 only checks that the process exists.
        if unsafe { libc::kill(pid, 0) } == 0 {
            return true;
        }
        std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
    }
    #[cfg(not(unix))]
    {
        let _ = pid;
        true
    }
}

fn file_name(path: &Path) -> Result<String> {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .ok_or_else(|| {
            Error::invalid(
                "output path",
                path.display(),
                "a path ending in a file name",
            )
        })
}

/// Longest file name part a staging name keeps: with `.`, `.partial-PID` and a figure's
/// extension it stays below the 255 bytes file systems allow.
const STAGED_NAME_MAX: usize = 200;

/// The part of a staging name that stands for the file name `name`: the name itself, or
/// for a long one its first bytes and a hash of the whole (so that a valid name of 250
/// bytes can still be staged, and two long names sharing a prefix do not collide).
fn staged_stem(name: &str) -> String {
    if name.len() <= STAGED_NAME_MAX {
        return name.to_string();
    }
    let mut cut = STAGED_NAME_MAX - 17;
    while !name.is_char_boundary(cut) {
        cut -= 1;
    }
    // FNV-1a, 64 bits: stable across runs and platforms.
    let hash = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    });
    format!("{}~{hash:016x}", &name[..cut])
}

/// `.NAME.KIND-PID` beside `path`.
fn beside(path: &Path, kind: &str, pid: u32) -> Result<PathBuf> {
    Ok(path.with_file_name(format!(".{}.{kind}-{pid}", staged_stem(&file_name(path)?))))
}

/// Removes what killed processes left beside `path` (staging files and directories,
/// previous runs set aside), and puts a previous run back when a kill came between its
/// rename aside and the new run's rename in. Never touches what a live process owns.
fn clean_stale(path: &Path) -> Result<()> {
    let name = staged_stem(&file_name(path)?);
    let parent = match path.parent().filter(|p| !p.as_os_str().is_empty()) {
        Some(p) => p.to_path_buf(),
        None => PathBuf::from("."),
    };
    let Ok(entries) = fs::read_dir(&parent) else {
        return Ok(());
    };
    let own = std::process::id();
    for entry in entries.flatten() {
        let entry_name = entry.file_name().to_string_lossy().into_owned();
        let Some(rest) = entry_name.strip_prefix(&format!(".{name}.")) else {
            continue;
        };
        // A staged figure keeps its target's extension ([`AtomicFile::create_rendered`]).
        let rest = match path.extension() {
            Some(ext) => rest
                .strip_suffix(&format!(".{}", ext.to_string_lossy()))
                .unwrap_or(rest),
            None => rest,
        };
        let Some((kind, pid)) = rest.rsplit_once('-') else {
            continue;
        };
        let Ok(pid) = pid.parse::<u32>() else {
            continue;
        };
        if !matches!(kind, "partial" | "old") || pid == own || pid_alive(pid) {
            continue;
        }
        let stale = entry.path();
        if kind == "old" && !path.exists() {
            fs::rename(&stale, path).map_err(|e| Error::io(&stale, e))?;
            log::warn!(
                "restored {}: a bkde run killed while replacing it had set it aside",
                path.display()
            );
            continue;
        }
        let res = if stale.is_dir() {
            fs::remove_dir_all(&stale)
        } else {
            fs::remove_file(&stale)
        };
        res.map_err(|e| Error::io(&stale, e))?;
        log::info!(
            "removed {}, left by process {pid} that is no longer running",
            stale.display()
        );
    }
    Ok(())
}

/// Checks that `path` can be written as an output file, before any work is done: not a
/// directory, in a directory that exists.
pub fn check_output_file(path: &Path) -> Result<()> {
    file_name(path)?;
    if path.is_dir() {
        return Err(Error::invalid(
            "output file",
            path.display(),
            "a file path, not a directory",
        ));
    }
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        if !parent.is_dir() {
            return Err(Error::invalid(
                "output file",
                path.display(),
                "a path in an existing directory",
            ));
        }
    }
    Ok(())
}

/// Checks a command's own output file (`--output`, `--plot`) before any work:
/// [`check_output_file`], and in no bkde run directory ([`run_holding`]): the run's marker
/// lists its files, so a file written there could replace one of them, and would be
/// deleted with the run.
pub fn check_command_output(path: &Path) -> Result<()> {
    check_output_file(path)?;
    let parent = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if let Some(run) = run_holding(parent) {
        return Err(Error::File {
            path: path.to_path_buf(),
            message: format!(
                "the output is inside the bkde run {} (it holds a {RUN_MARKER} marker): \
                 writing there could replace that run's files; write it elsewhere",
                run.display()
            ),
        });
    }
    Ok(())
}

/// The bkde run directory (one holding a [`RUN_MARKER`]) that `dir` is or lies in, if any.
pub fn run_holding(dir: &Path) -> Option<PathBuf> {
    let dir = dir.canonicalize().ok()?;
    dir.ancestors()
        .find(|d| d.join(RUN_MARKER).is_file())
        .map(Path::to_path_buf)
}

/// Checks a command's output files before any work: each writable and in no run
/// ([`check_command_output`]), none inside `protected` (the directory of the model the command
/// reads, [`check_outside`]), no two the same file, and each with the extension its role
/// needs when one is given (`Some("png")` for a figure). `outputs` pairs each path with the
/// option that named it (`--output`, `--plot`).
pub fn check_outputs(outputs: &[(&Path, &str, Option<&str>)], protected: &Path) -> Result<()> {
    for (i, (path, what, ext)) in outputs.iter().enumerate() {
        check_outside(path, protected, what)?;
        check_command_output(path)?;
        if let Some(ext) = ext {
            let ok = path
                .extension()
                .is_some_and(|e| e.to_string_lossy().eq_ignore_ascii_case(ext));
            if !ok {
                return Err(Error::File {
                    path: path.to_path_buf(),
                    message: format!("{what} must be a .{ext} file"),
                });
            }
        }
        for (other, other_what, _) in &outputs[..i] {
            if same_file_path(path, other) {
                return Err(Error::File {
                    path: path.to_path_buf(),
                    message: format!("{what} is the same file as {other_what}: give each its own"),
                });
            }
        }
    }
    Ok(())
}

/// Whether two output paths name the same file (their directories resolved, the names
/// compared as given).
fn same_file_path(a: &Path, b: &Path) -> bool {
    let split = |p: &Path| {
        let dir = p
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        (
            dir.canonicalize().ok(),
            p.file_name().map(|n| n.to_os_string()),
        )
    };
    let ((da, na), (db, nb)) = (split(a), split(b));
    na.is_some() && na == nb && (da == db || a == b)
}

/// Refuses an output file inside `dir` (a model's or a run's directory): it could
/// overwrite the model, and would be lost when the run is replaced. `what` names the
/// output for the message (`--output`).
pub fn check_outside(output: &Path, dir: &Path, what: &str) -> Result<()> {
    let parent = match output.parent().filter(|p| !p.as_os_str().is_empty()) {
        Some(p) => p.to_path_buf(),
        None => PathBuf::from("."),
    };
    let (Ok(parent), Ok(dir)) = (parent.canonicalize(), dir.canonicalize()) else {
        return Ok(());
    };
    if parent.starts_with(&dir) {
        return Err(Error::File {
            path: output.to_path_buf(),
            message: format!(
                "{what} is inside the model's directory {}: write it elsewhere",
                dir.display()
            ),
        });
    }
    Ok(())
}

/// Refuses an output directory that is the model's (or run's) directory `dir`, lies inside
/// it, or holds it: replacing it would delete the model the command reads.
pub fn check_apart(output_dir: &Path, dir: &Path) -> Result<()> {
    let Ok(dir) = dir.canonicalize() else {
        return Ok(());
    };
    // The output may not exist yet: compare its nearest existing ancestor, then the rest.
    let mut base = output_dir.to_path_buf();
    let mut rest = Vec::new();
    while !base.exists() {
        match (base.parent(), base.file_name()) {
            (Some(parent), Some(name)) => {
                rest.push(name.to_os_string());
                base = if parent.as_os_str().is_empty() {
                    PathBuf::from(".")
                } else {
                    parent.to_path_buf()
                };
            }
            _ => return Ok(()),
        }
    }
    let Ok(mut out) = base.canonicalize() else {
        return Ok(());
    };
    for name in rest.into_iter().rev() {
        out.push(name);
    }
    if out.starts_with(&dir) || dir.starts_with(&out) {
        return Err(Error::File {
            path: output_dir.to_path_buf(),
            message: format!(
                "the output directory {} the model's run {}, which replacing it would delete: \
                 write it elsewhere",
                if out.starts_with(&dir) {
                    "is or lies inside"
                } else {
                    "holds"
                },
                dir.display()
            ),
        });
    }
    Ok(())
}

/// Bytes free to an unprivileged user on the file system that would hold `path` (`None`
/// where that cannot be asked).
pub fn free_bytes(path: &Path) -> Option<u64> {
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        let dir = match path.parent().filter(|p| !p.as_os_str().is_empty()) {
            Some(p) => p,
            None => Path::new("."),
        };
        let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
        // SAFETY: statvfs writes into the zeroed struct it is given, and only reads the
        // NUL-terminated path.
        unsafe {
            let mut st: libc::statvfs = std::mem::zeroed();
            if libc::statvfs(c.as_ptr(), &mut st) != 0 {
                return None;
            }
            Some((st.f_bavail as u64).saturating_mul(st.f_frsize as u64))
        }
    }
    #[cfg(not(unix))]
    {
        let _ = path;
        None
    }
}

/// Refuses, before any work, an output that cannot fit: `at_least` is a lower bound of its
/// size in bytes (a CSV of `rows` rows is at least a few bytes a row).
pub fn check_fits(path: &Path, what: &str, at_least: u64) -> Result<()> {
    if let Some(free) = free_bytes(path) {
        if at_least > free {
            return Err(Error::File {
                path: path.to_path_buf(),
                message: format!(
                    "{what} needs at least {} and the file system has {} free",
                    human_bytes(at_least),
                    human_bytes(free)
                ),
            });
        }
    }
    Ok(())
}

/// `12.3 GB`.
pub fn human_bytes(b: u64) -> String {
    let b = b as f64;
    match b {
        b if b >= 1e12 => format!("{:.1} TB", b / 1e12),
        b if b >= 1e9 => format!("{:.1} GB", b / 1e9),
        b if b >= 1e6 => format!("{:.1} MB", b / 1e6),
        b => format!("{:.0} kB", b / 1e3),
    }
}

/// A file that appears under its name only when [`AtomicFile::commit`] succeeds.
#[derive(Debug)]
pub struct AtomicFile {
    target: PathBuf,
    staged: PathBuf,
    writer: BufWriter<fs::File>,
    committed: bool,
}

impl AtomicFile {
    /// Starts writing `path` (its directory must exist).
    pub fn create(path: &Path) -> Result<Self> {
        Self::staged_as(path, beside(path, "partial", std::process::id())?)
    }

    /// Starts a file that a renderer writes by path (a figure): staged as
    /// [`AtomicFile::create`] does, but under a name that keeps `path`'s extension, from
    /// which the renderer picks the format. Render into [`AtomicFile::staged_path`], then
    /// commit.
    pub fn create_rendered(path: &Path) -> Result<Self> {
        let mut staged = beside(path, "partial", std::process::id())?;
        if let Some(ext) = path.extension() {
            let mut name = staged.file_name().unwrap_or_default().to_os_string();
            name.push(".");
            name.push(ext);
            staged.set_file_name(name);
        }
        Self::staged_as(path, staged)
    }

    /// `path` written at `staged` until the commit.
    fn staged_as(path: &Path, staged: PathBuf) -> Result<Self> {
        check_output_file(path)?;
        clean_stale(path)?;
        let file = fs::File::create(&staged).map_err(|e| Error::io(&staged, e))?;
        register(&staged);
        Ok(Self {
            target: path.to_path_buf(),
            staged,
            writer: BufWriter::new(file),
            committed: false,
        })
    }

    /// The buffered writer.
    pub fn writer(&mut self) -> &mut BufWriter<fs::File> {
        &mut self.writer
    }

    /// Where the file is staged until the commit.
    pub fn staged_path(&self) -> &Path {
        &self.staged
    }

    /// Flushes, syncs and renames the file into place.
    pub fn commit(self) -> Result<()> {
        commit_all(vec![self])
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_file(&self.staged);
            unregister(&self.staged);
        }
    }
}

/// Commits staged files together: every one is flushed and synced first (an error there
/// commits none), then all are renamed into place at once, under the lock that a signal's
/// clean-up takes, so an interrupt sees either none of them or all.
pub fn commit_all(mut files: Vec<AtomicFile>) -> Result<()> {
    for f in &mut files {
        f.writer.flush().map_err(|e| Error::io(&f.staged, e))?;
        // A rendered file was rewritten by path; its handle still names the same inode.
        f.writer
            .get_ref()
            .sync_all()
            .map_err(|e| Error::io(&f.staged, e))?;
    }
    let mut lock = registry();
    for f in &mut files {
        fs::rename(&f.staged, &f.target).map_err(|e| Error::io(&f.target, e))?;
        f.committed = true;
        // Unregistered under the same lock: an interrupt that waited for it finds nothing
        // staged and says so truthfully (not "nothing was written").
        lock.staged.retain(|p| p != &f.staged);
        // An interrupt here waits for the lock: every file lands, or (before) none.
        interrupt_point("interrupt-between-outputs");
    }
    drop(lock);
    Ok(())
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = AtomicFile::create(path)?;
    f.writer()
        .write_all(bytes)
        .map_err(|e| Error::io(path, e))?;
    f.commit()
}

/// What a committed run directory became.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Committed {
    /// Where the run is.
    pub path: PathBuf,
    /// Set when a failed run was written beside a complete one: the complete run, kept.
    pub kept: Option<PathBuf>,
}

/// What is at a run directory's destination.
#[derive(Debug, Clone, PartialEq)]
enum Existing {
    Nothing,
    Empty,
    Run(RunMarker),
}

/// What `path` holds, or an error if bkde must not replace it.
fn existing(path: &Path) -> Result<Existing> {
    if !path.exists() {
        return Ok(Existing::Nothing);
    }
    if !path.is_dir() {
        return Err(Error::invalid(
            "output directory",
            path.display(),
            "a directory path, not a file",
        ));
    }
    if let Some(marker) = RunMarker::read(path)? {
        let foreign = foreign_files(path, &marker)?;
        if !foreign.is_empty() {
            const SHOWN: usize = 5;
            let mut list = foreign
                .iter()
                .take(SHOWN)
                .cloned()
                .collect::<Vec<_>>()
                .join(", ");
            if foreign.len() > SHOWN {
                list.push_str(&format!(" and {} more", foreign.len() - SHOWN));
            }
            return Err(Error::File {
                path: path.to_path_buf(),
                message: format!(
                    "this bkde run directory also holds {list}, which bkde did not write and a \
                     new run would delete: move them out, or choose another output directory"
                ),
            });
        }
        return Ok(Existing::Run(marker));
    }
    let mut entries = fs::read_dir(path).map_err(|e| Error::io(path, e))?;
    if entries.next().is_none() {
        Ok(Existing::Empty)
    } else {
        Err(Error::invalid(
            "output directory",
            path.display(),
            "a new or empty directory, or a run directory bkde wrote (it holds other files \
             and no .bkde-run marker; bkde replaces only its own runs)",
        ))
    }
}

/// Every file under `dir` (not directories), relative, `/`-separated, sorted.
fn list_files(dir: &Path) -> Result<Vec<String>> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<String>) -> Result<()> {
        for entry in fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
            let entry = entry.map_err(|e| Error::io(dir, e))?;
            let path = entry.path();
            let kind = entry.file_type().map_err(|e| Error::io(&path, e))?;
            if kind.is_dir() {
                walk(root, &path, out)?;
            } else {
                let rel = path.strip_prefix(root).unwrap_or(&path);
                let parts: Vec<_> = rel.iter().map(|c| c.to_string_lossy()).collect();
                out.push(parts.join("/"));
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out)?;
    out.sort();
    Ok(out)
}

/// The files of run directory `dir` that its marker does not list (the marker itself
/// aside): what replacing it would delete that bkde did not write.
fn foreign_files(dir: &Path, marker: &RunMarker) -> Result<Vec<String>> {
    let listed = marker.files.as_deref().unwrap_or(&[]);
    Ok(list_files(dir)?
        .into_iter()
        .filter(|f| f != RUN_MARKER && listed.binary_search(f).is_err())
        .collect())
}

/// A run directory, staged from the start of the work until [`OutputDir::commit`].
#[derive(Debug)]
pub struct OutputDir {
    target: PathBuf,
    staged: PathBuf,
    command: String,
    committed: bool,
    /// Parent folders [`OutputDir::create`] made, deepest first.
    made: Vec<PathBuf>,
}

impl OutputDir {
    /// Checks the destination and stages a new run directory for it. Call it before the
    /// work: a destination that is a file, a directory of someone else's files, or one
    /// that cannot be created fails here.
    pub fn create(path: &Path, command: &str) -> Result<Self> {
        Self::create_replacing(path, command, false)
    }

    /// [`OutputDir::create`]; a run directory another command wrote (a long `bkde run`
    /// under an `edmd`) is refused unless `replace` (the CLI's `--replace`).
    pub fn create_replacing(path: &Path, command: &str, replace: bool) -> Result<Self> {
        if let Existing::Run(marker) = existing(path)? {
            if marker.command != command && !replace {
                let status = match marker.status {
                    RunStatus::Complete => "complete",
                    RunStatus::Failed => "failed",
                };
                return Err(Error::File {
                    path: path.to_path_buf(),
                    message: format!(
                        "holds a {status} run of `bkde {}`, which `bkde {command}` would replace: pass --replace to replace it, or choose another output directory",
                        marker.command
                    ),
                });
            }
        }
        // The folders made for it, deepest first: removed again if the run never lands.
        let mut made = Vec::new();
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            let mut missing = Some(parent);
            while let Some(dir) = missing.filter(|d| !d.as_os_str().is_empty() && !d.exists()) {
                made.push(dir.to_path_buf());
                missing = dir.parent();
            }
            fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        clean_stale(path)?;
        let staged = beside(path, "partial", std::process::id())?;
        if staged.exists() {
            fs::remove_dir_all(&staged).map_err(|e| Error::io(&staged, e))?;
        }
        fs::create_dir(&staged).map_err(|e| Error::io(&staged, e))?;
        register(&staged);
        Ok(Self {
            target: path.to_path_buf(),
            staged,
            command: command.to_string(),
            committed: false,
            made,
        })
    }

    /// Path of `name` inside the staged directory.
    pub fn file(&self, name: &str) -> PathBuf {
        self.staged.join(name)
    }

    /// Final location (of a complete run).
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Moves the finished directory into place with its marker. A failed run whose
    /// destination holds a complete run goes beside it (`NAME.failed`, or `NAME.failed.2`
    /// ... when that is not bkde's), and the complete run stays.
    pub fn commit(mut self, status: RunStatus) -> Result<Committed> {
        let marker = RunMarker {
            format: RUN_FORMAT.into(),
            command: self.command.clone(),
            status,
            version: env!("CARGO_PKG_VERSION").into(),
            files: Some(list_files(&self.staged)?),
        };
        let mut bytes = serde_json::to_vec_pretty(&marker)?;
        bytes.push(b'\n');
        write_atomic(&self.file(RUN_MARKER), &bytes)?;
        kill_point("kill-before-commit");

        let (dest, kept) = match existing(&self.target) {
            Ok(Existing::Run(m))
                if status == RunStatus::Failed && m.status == RunStatus::Complete =>
            {
                (self.free_sibling("failed")?, Some(self.target.clone()))
            }
            Ok(_) => (self.target.clone(), None),
            // Someone put files there during the run: keep them, and the run too.
            Err(e) => {
                let dest = self.free_sibling("new")?;
                log::warn!("{e}; the run goes to {} instead", dest.display());
                (dest, None)
            }
        };
        self.move_into(&dest)?;
        Ok(Committed { path: dest, kept })
    }

    /// The first of `NAME.SUFFIX`, `NAME.SUFFIX.2`, ... that bkde may write.
    fn free_sibling(&self, suffix: &str) -> Result<PathBuf> {
        let name = file_name(&self.target)?;
        let mut k = 1u32;
        loop {
            let candidate = self.target.with_file_name(if k == 1 {
                format!("{name}.{suffix}")
            } else {
                format!("{name}.{suffix}.{k}")
            });
            if existing(&candidate).is_ok() {
                return Ok(candidate);
            }
            k += 1;
        }
    }

    /// Replaces `dest` by the staged directory.
    fn move_into(&mut self, dest: &Path) -> Result<()> {
        let staged = self.staged.clone();
        let mut lock = registry();
        if !dest.exists() {
            match fs::rename(&staged, dest) {
                Ok(()) => {
                    self.committed = true;
                    // Unregistered under the lock, as in [`commit_all`].
                    lock.staged.retain(|p| p != &staged);
                    lock.landed.push(dest.to_path_buf());
                    return Ok(());
                }
                // Another process's run landed there first: replace it as any run (the
                // last one wins), below.
                Err(_) if dest.is_dir() && matches!(existing(dest), Ok(Existing::Run(_))) => {}
                Err(e) => return Err(Error::io(dest, e)),
            }
        }
        if !fault("no-exchange") && exchange(&staged, dest)? {
            // The previous run now sits at the staging name: no longer unfinished work,
            // a leftover to remove, and the new run has landed. All under the lock, so an
            // interrupt from here on says so.
            self.committed = true;
            lock.staged.retain(|p| p != &staged);
            lock.leftovers.push(staged.clone());
            lock.landed.push(dest.to_path_buf());
            drop(lock);
            kill_point("kill-after-exchange");
            interrupt_point("interrupt-after-exchange");
            fs::remove_dir_all(&staged).map_err(|e| Error::io(&staged, e))?;
            registry().leftovers.retain(|p| p != &staged);
            return Ok(());
        }
        let aside = beside(dest, "old", std::process::id())?;
        if aside.exists() {
            fs::remove_dir_all(&aside).map_err(|e| Error::io(&aside, e))?;
        }
        fs::rename(dest, &aside).map_err(|e| Error::io(dest, e))?;
        kill_point("kill-after-aside");
        if let Err(e) = fs::rename(&staged, dest) {
            let _ = fs::rename(&aside, dest);
            return Err(Error::io(dest, e));
        }
        self.committed = true;
        lock.staged.retain(|p| p != &staged);
        lock.leftovers.push(aside.clone());
        lock.landed.push(dest.to_path_buf());
        drop(lock);
        interrupt_point("interrupt-after-aside");
        fs::remove_dir_all(&aside).map_err(|e| Error::io(&aside, e))?;
        registry().leftovers.retain(|p| p != &aside);
        Ok(())
    }
}

impl Drop for OutputDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_dir_all(&self.staged);
            unregister(&self.staged);
            // Folders made for a run that never landed go too, while empty (remove_dir
            // leaves a folder someone has put something in since).
            for dir in &self.made {
                if fs::remove_dir(dir).is_err() {
                    break;
                }
            }
        }
    }
}

/// Swaps `a` and `b` atomically; `Ok(false)` where the system or file system cannot.
#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> Result<bool> {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    let c = |p: &Path| {
        CString::new(p.as_os_str().as_bytes())
            .map_err(|_| Error::invalid("output path", p.display(), "a path without NUL bytes"))
    };
    let (ca, cb) = (c(a)?, c(b)?);
    // SAFETY: both are valid NUL-terminated paths; renameat2 only reads them.
    let rc = unsafe {
        libc::syscall(
            libc::SYS_renameat2,
            libc::AT_FDCWD,
            ca.as_ptr(),
            libc::AT_FDCWD,
            cb.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if rc == 0 {
        return Ok(true);
    }
    let err = std::io::Error::last_os_error();
    match err.raw_os_error() {
        Some(libc::EINVAL) | Some(libc::ENOSYS) | Some(libc::EOPNOTSUPP) => Ok(false),
        _ => Err(Error::io(b, err)),
    }
}

#[cfg(not(target_os = "linux"))]
fn exchange(_a: &Path, _b: &Path) -> Result<bool> {
    Ok(false)
}
