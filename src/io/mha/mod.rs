//! Sequence files.

mod header;
mod write;

pub use header::*;
pub use write::{format_transform, SequenceWriter};
