//! The dataset folder.

mod read;
mod write;

pub use read::*;
pub use write::{dataset_entry, frame_file_name, simulate_to_folder, write_dataset, write_tables};
