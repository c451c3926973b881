//! The library's error type: every variant names the file, line, frame or field.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A problem with a whole file (missing, unreadable, wrong format).
    #[error("{}: {msg}", path.display())]
    File { path: PathBuf, msg: String },
    /// A problem at one line of a text file.
    #[error("{} line {line}: {msg}", path.display())]
    Line {
        path: PathBuf,
        line: usize,
        msg: String,
    },
    /// A problem with one frame.
    #[error("{}: sequence {sequence} frame {frame}: {msg}", path.display())]
    Frame {
        path: PathBuf,
        sequence: u8,
        frame: u32,
        msg: String,
    },
    /// An operating-system error on a path (the message is the system's; it is shown once,
    /// not again as a cause).
    #[error("{}: {err}", path.display())]
    Io { path: PathBuf, err: std::io::Error },
    /// A setting or argument that cannot be used.
    #[error("{0}")]
    Invalid(String),
    /// No GPU adapter, or the GPU failed (device lost, shader rejected, limits exceeded).
    #[error("GPU: {0}")]
    Gpu(String),
}

impl Error {
    pub fn file(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::File {
            path: path.into(),
            msg: msg.into(),
        }
    }

    pub fn line(path: impl Into<PathBuf>, line: usize, msg: impl Into<String>) -> Self {
        Error::Line {
            path: path.into(),
            line,
            msg: msg.into(),
        }
    }

    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            err: source,
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
