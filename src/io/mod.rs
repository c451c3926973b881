//! Files: the dataset folder ([`dataset`], docs/formats.md), PNG frames ([`png`]), PLUS's
//! sequence files ([`mha`]) and XML ([`plus`]), conversions between them ([`convert`]),
//! and writes that never leave a half-written file behind (here). Uses the recording, the
//! image, the marker detector's limits and the simulator (a simulation written straight
//! into a folder); nothing above them.

pub mod convert;
pub mod dataset;
pub mod mha;
pub mod plus;
pub mod png;
pub mod recordings;

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// The most bytes each input is read to (docs/formats.md, "Reading inputs"): a file
/// larger than its limit is refused before it is read, and a file that grows while read
/// (a link to `/dev/zero`) stops at the limit.
pub mod limits {
    /// `dataset.json`.
    pub const DATASET_JSON: u64 = 1 << 20;
    /// `frames.csv`: ~1.7 million rows.
    pub const FRAMES_CSV: u64 = 128 << 20;
    /// `poses.csv`: ~3 million samples (50 minutes at 1 kHz).
    pub const POSES_CSV: u64 = 256 << 20;
    /// `truth.json`.
    pub const TRUTH_JSON: u64 = 512 << 20;
    /// A PLUS configuration or results XML.
    pub const PLUS_XML: u64 = 64 << 20;
    /// An image file (a frame or `orb`'s image; PNG, JPEG, TIFF or BMP).
    pub const IMAGE: u64 = 256 << 20;
    /// `breathing.csv`: ~4 million samples (an hour at 1 kHz).
    pub const BREATHING_CSV: u64 = 128 << 20;
}

/// Opens `path` for reading if it is a regular file (a symlink to one is followed) of at
/// most `limit` bytes; `what` names the input in the error. A device, a pipe (which could
/// block forever or never end), a socket or a folder is refused.
pub fn open_regular(path: &Path, limit: u64, what: &str) -> Result<std::fs::File> {
    let m = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if m.is_dir() {
        return Err(Error::file(path, format!("is a folder, not {what}")));
    }
    if !m.is_file() {
        return Err(Error::file(
            path,
            format!(
                "is not a regular file (a device, a pipe or a socket): {what} is read from a file"
            ),
        ));
    }
    if m.len() > limit {
        return Err(Error::file(
            path,
            format!(
                "is {} bytes; {what} is at most {} MiB",
                m.len(),
                limit >> 20
            ),
        ));
    }
    std::fs::File::open(path).map_err(|e| Error::io(path, e))
}

/// Why a file a folder's own listing names (frames.csv's frames, dataset.json's recordings
/// and matrix files) is not one sonocal opens: a folder cannot make it read what lies
/// elsewhere.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NotInside {
    /// Its name leaves the folder (a leading `/`, a `..`) or is empty.
    Named,
    /// There is no such file.
    Missing,
    /// A folder, a device or a pipe.
    NotRegular,
    /// A symbolic link leading out of the folder.
    LeadsOut,
}

/// Whether `rel` names something inside a folder by its components alone (relative, no `..`).
pub fn names_inside(rel: &Path) -> bool {
    !rel.as_os_str().is_empty()
        && rel.components().all(|k| {
            matches!(
                k,
                std::path::Component::Normal(_) | std::path::Component::CurDir
            )
        })
}

/// `root/rel` when it is a regular file inside `root` (`real_root`: `root` canonicalised,
/// once per listing), else why not.
pub fn file_inside(
    root: &Path,
    real_root: &Path,
    rel: &Path,
) -> std::result::Result<PathBuf, NotInside> {
    if !names_inside(rel) {
        return Err(NotInside::Named);
    }
    let file = root.join(rel);
    match std::fs::metadata(&file) {
        Ok(m) if m.is_file() => {}
        Ok(_) => return Err(NotInside::NotRegular),
        Err(_) => return Err(NotInside::Missing),
    }
    if !std::fs::canonicalize(&file).is_ok_and(|f| f.starts_with(real_root)) {
        return Err(NotInside::LeadsOut);
    }
    Ok(file)
}

/// Checks, before any work, that an input file is there and a regular file (a symlink
/// to one is followed): a folder, a device, a pipe or a socket is refused now, not
/// after the computation that needs it.
pub fn check_input_file(path: &Path) -> Result<()> {
    let m = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if m.is_dir() {
        return Err(Error::file(path, "is a folder, not a file"));
    }
    if !m.is_file() {
        return Err(Error::file(
            path,
            "is not a regular file (a device, a pipe or a socket): inputs are read from files",
        ));
    }
    Ok(())
}

/// Reads a text input whole under [`open_regular`]'s rules: never more than `limit`
/// bytes, whatever the file does while it is read.
pub fn read_text(path: &Path, limit: u64, what: &str) -> Result<String> {
    use std::io::Read;
    let f = open_regular(path, limit, what)?;
    let mut bytes = Vec::new();
    f.take(limit + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| Error::io(path, e))?;
    if bytes.len() as u64 > limit {
        return Err(Error::file(
            path,
            format!(
                "grew past {} MiB while read; {what} is at most that",
                limit >> 20
            ),
        ));
    }
    String::from_utf8(bytes).map_err(|e| {
        Error::file(
            path,
            format!("is not UTF-8 text (byte {})", e.utf8_error().valid_up_to()),
        )
    })
}

/// Where a write to `path` goes.
enum Target {
    /// A regular file, or nothing yet: written through a temporary file and a rename.
    File(PathBuf),
    /// A character device or a pipe (`/dev/null`, `/dev/stdout`, a FIFO): written
    /// through, never replaced.
    Stream,
}

/// What writing to `path` would do, or why it may not: a symlink is followed (its
/// target is replaced, the link kept), a folder or a block device is refused, and the
/// folder the file goes in must exist.
fn target(path: &Path) -> Result<Target> {
    use std::os::unix::fs::FileTypeExt;
    let refuse = |msg: &str| {
        Err(Error::File {
            path: path.to_path_buf(),
            msg: msg.into(),
        })
    };
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_symlink() => match std::fs::metadata(path) {
            // `/dev/stdout` onto a pipe or a terminal: written through.
            Ok(t) if t.file_type().is_char_device() || t.file_type().is_fifo() => {
                Ok(Target::Stream)
            }
            Ok(_) => match std::fs::canonicalize(path) {
                Ok(real) if real != path => target(&real),
                _ => refuse("a symbolic link that cannot be resolved: not written"),
            },
            Err(_) => refuse("a symbolic link to nothing: not written"),
        },
        Ok(m) if m.is_dir() => refuse("is a folder, not a file"),
        Ok(m) if m.file_type().is_block_device() => refuse("is a block device: not written"),
        Ok(m) if m.file_type().is_char_device() || m.file_type().is_fifo() => Ok(Target::Stream),
        Ok(m) if m.file_type().is_socket() => refuse("is a socket: not written"),
        Ok(_) => Ok(Target::File(path.to_path_buf())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let parent = match path.parent() {
                Some(p) if !p.as_os_str().is_empty() => p,
                _ => Path::new("."),
            };
            if parent.is_dir() {
                Ok(Target::File(path.to_path_buf()))
            } else {
                refuse(&format!("the folder {} does not exist", parent.display()))
            }
        }
        Err(e) => Err(Error::io(path, e)),
    }
}

/// The regular file a multi-part writer (a sequence file) replaces at `path`: a symlink's
/// target; anything but a regular file or nothing is refused.
pub fn regular_target(path: &Path) -> Result<PathBuf> {
    match target(path)? {
        Target::File(real) => Ok(real),
        Target::Stream => Err(Error::File {
            path: path.to_path_buf(),
            msg: "is a device or a pipe; a sequence file is written to a regular file".into(),
        }),
    }
}

/// Checks, before any work, that [`write_atomic`] could write `path`: its folder exists,
/// it is not a folder or a block device, and a file can be created beside it (a
/// read-only or missing folder is found now, not after the calibration).
pub fn check_writable(path: &Path) -> Result<()> {
    match target(path)? {
        Target::Stream => Ok(()),
        Target::File(real) => {
            let probe = temp_sibling(&real);
            std::fs::File::create(&probe).map_err(|e| Error::io(&real, e))?;
            let _ = std::fs::remove_file(&probe);
            Ok(())
        }
    }
}

/// Checks, before any work, a file output under the one policy every command follows: it
/// is writable ([`check_writable`]), and a file already there is replaced only with
/// `force` (a device or a pipe is written through, never "replaced", so it needs none).
pub fn check_file_output(path: &Path, force: bool) -> Result<()> {
    if let Target::File(real) = target(path)? {
        if !force && real.exists() {
            return Err(Error::file(path, "exists; pass --force to replace it"));
        }
    }
    check_writable(path)
}

/// What a folder output may replace under `--force`: the names its writer puts at the
/// top of the folder (a dataset's tables and `frames/`, an export's transforms and
/// figures). A folder holding anything else is never replaced.
pub type Owned = fn(&str) -> bool;

/// Checks, before any work, a folder output (a dataset, an export): its parent exists
/// and takes a new entry; the folder is absent or empty, or, with `force`, holds only
/// what `owned` says its writer writes there.
pub fn check_folder_output(out: &Path, force: bool, owned: Owned) -> Result<()> {
    match std::fs::symlink_metadata(out) {
        Ok(m) if m.file_type().is_symlink() => {
            return Err(Error::file(
                out,
                "is a symbolic link; name the folder itself",
            ))
        }
        Ok(m) if !m.is_dir() => return Err(Error::file(out, "exists and is not a folder")),
        Ok(_) => {
            let entries = std::fs::read_dir(out).map_err(|e| Error::io(out, e))?;
            let names: Vec<String> = entries
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect();
            if !names.is_empty() && !force {
                return Err(Error::file(
                    out,
                    "exists and is not empty; pass --force to replace it",
                ));
            }
            if let Some(foreign) = names.iter().find(|n| !owned(n)) {
                return Err(Error::file(
                    out,
                    format!(
                        "holds {}, which sonocal does not write there; not replaced, even with --force",
                        crate::error::shown(foreign)
                    ),
                ));
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(Error::io(out, e)),
    }
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if !parent.is_dir() {
        return Err(Error::file(
            out,
            format!("the folder {} does not exist", parent.display()),
        ));
    }
    let probe = temp_sibling(out);
    std::fs::create_dir(&probe).map_err(|e| Error::io(out, e))?;
    let _ = std::fs::remove_dir(&probe);
    Ok(())
}

/// Writes a folder output whole or not at all: `fill` writes into a hidden sibling that
/// replaces `out` when it succeeds (and is removed when it fails). `out` is checked with
/// [`check_folder_output`] first; a folder it replaces is removed only after the new one
/// is in place.
pub fn write_staged(
    out: &Path,
    force: bool,
    owned: Owned,
    fill: impl FnOnce(&Path) -> Result<()>,
) -> Result<()> {
    check_folder_output(out, force, owned)?;
    sweep_stale(out);
    let staging = temp_sibling(out);
    let _ = std::fs::remove_dir_all(&staging);
    let result = fill(&staging).and_then(|_| {
        if !out.exists() {
            return std::fs::rename(&staging, out).map_err(|e| Error::io(out, e));
        }
        let old = out.with_file_name(format!(
            ".{}.old-{}",
            out.file_name()
                .map(|n| n.to_string_lossy())
                .unwrap_or_default(),
            std::process::id()
        ));
        std::fs::rename(out, &old).map_err(|e| Error::io(out, e))?;
        if let Err(e) = std::fs::rename(&staging, out) {
            let _ = std::fs::rename(&old, out);
            return Err(Error::io(out, e));
        }
        let _ = std::fs::remove_dir_all(&old);
        Ok(())
    });
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    result
}

/// Removes what an earlier, killed writer of `path` left beside it: `.NAME.tmp-PID`,
/// `.NAME.pixels.tmp-PID` and `.NAME.old-PID` whose process is gone. Another running
/// writer's are left alone.
pub fn sweep_stale(path: &Path) {
    let (Some(name), Some(parent)) = (path.file_name(), path.parent()) else {
        return;
    };
    let parent = if parent.as_os_str().is_empty() {
        Path::new(".")
    } else {
        parent
    };
    let name = name.to_string_lossy();
    let stem = Path::new(name.as_ref())
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let prefixes = [
        format!(".{name}.tmp-"),
        format!(".{name}.old-"),
        format!(".{stem}.pixels.tmp-"),
    ];
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    for e in entries.flatten() {
        let n = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = prefixes
            .iter()
            .find_map(|p| n.strip_prefix(p.as_str()))
            .and_then(|rest| rest.parse::<u32>().ok())
        else {
            continue;
        };
        if pid == std::process::id() || Path::new(&format!("/proc/{pid}")).exists() {
            continue;
        }
        let p = e.path();
        let _ = if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename,
/// so that a reader sees either the old file or the whole new one. A symlink is followed
/// and its target replaced; a character device or a pipe is written through (never
/// replaced: `--json /dev/stdout` works and `/dev/null` stays a device); a folder, a
/// block device or a socket is refused.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let path = match target(path)? {
        Target::Stream => {
            return std::fs::OpenOptions::new()
                .write(true)
                .open(path)
                .and_then(|mut f| f.write_all(bytes))
                .map_err(|e| Error::io(path, e));
        }
        Target::File(real) => real,
    };
    let path = path.as_path();
    let tmp = temp_sibling(path);
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    Ok(())
}

/// `DIR/.NAME.tmp-PID` beside `path`.
pub fn temp_sibling(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}
