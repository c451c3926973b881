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
            msg: cut(&msg.into(), MAX_MESSAGE_CHARS),
        }
    }

    pub fn line(path: impl Into<PathBuf>, line: usize, msg: impl Into<String>) -> Self {
        Error::Line {
            path: path.into(),
            line,
            msg: cut(&msg.into(), MAX_MESSAGE_CHARS),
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

/// The most characters of a message a file's content can put in an error: a parser that
/// quotes the offending text (serde quotes a whole string value) must not echo a 10 MB
/// field back at the user.
pub const MAX_MESSAGE_CHARS: usize = 240;

/// The most characters of one offending value [`shown`] quotes.
pub const MAX_SHOWN_CHARS: usize = 60;

/// `s` cut to `max` characters, with how many more there were.
pub fn cut(s: &str, max: usize) -> String {
    match s.char_indices().nth(max) {
        None => s.to_string(),
        Some((at, _)) => format!(
            "{}… ({} more characters)",
            &s[..at],
            s[at..].chars().count()
        ),
    }
}

/// A number as a message shows it: as written when it is of a reasonable size, in
/// exponent notation when very large or small (1e308 is not printed as 309 digits).
pub fn shown_number(v: f64) -> String {
    if v == 0.0 || !v.is_finite() || (1e-6..1e15).contains(&v.abs()) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// A value from the input as an error quotes it: in quotes, cut to
/// [`MAX_SHOWN_CHARS`] characters.
pub fn shown(s: &str) -> String {
    match s.char_indices().nth(MAX_SHOWN_CHARS) {
        None => format!("{s:?}"),
        Some((at, _)) => format!("{:?}…", &s[..at]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_input_is_cut_in_messages() {
        let big = "9".repeat(10_000_000);
        let e = Error::file("x.json", format!("invalid number {big}"));
        let text = e.to_string();
        assert!(text.len() < MAX_MESSAGE_CHARS + 80, "{}", text.len());
        assert!(text.contains("more characters"), "{text}");
        assert!(shown(&big).len() <= MAX_SHOWN_CHARS + 8);
        assert_eq!(shown("ab"), "\"ab\"");
        assert_eq!(cut("héllo", 2), "hé… (3 more characters)");
        assert_eq!(cut("héllo", 5), "héllo");
    }
}
