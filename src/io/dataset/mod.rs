//! The dataset folder (docs/formats.md): `meta.rs` parses dataset.json, `read.rs` checks it whole and reads it (pixels
//! one frame at a time), `write.rs` writes it atomically, from memory or a simulation
//! streamed. Uses the recording, the image and the file policy of [`crate::io`].

mod meta;
mod read;
mod write;

pub use meta::*;
pub use read::*;
pub use write::{dataset_entry, frame_file_name, simulate_to_folder, write_dataset, write_tables};
