//! PLUS / MetaImage sequence files, read (`header.rs` checks the header whole, `read.rs`
//! streams the frames) and written (`write.rs`). Uses the image, the error and the file
//! policy of [`crate::io`] only.
//!
//! The files: `.mha` / `.igs.mha` (header and pixels in one file,
//! `ElementDataFile = LOCAL`) and `.mhd` (header) + `.raw` / `.zraw` (pixels), 8-bit
//! frames, zlib-compressed or not, with PLUS's per-frame fields
//! (`Seq_FrameNNNN_<Name>`: `…Transform` as 16 numbers row-major in mm,
//! `…TransformStatus` OK/INVALID, `Timestamp` in s, `ImageStatus`).
//!
//! The format is MetaImage's (ITK) with PLUS's per-frame keys (PLUS toolkit,
//! `vtkPlusMetaImageSequenceIO`); this is an implementation from those descriptions.
//!
//! Reading streams frame by frame: [`SequenceReader::open`] parses and checks the whole
//! header (every transform has 16 finite numbers, the frame indices fit `DimSize`, the
//! data's size agrees with the header), then [`SequenceReader::next_frame`] inflates or
//! reads one frame at a time. Writing ([`SequenceWriter`]) streams the pixels to a
//! temporary file and writes the header (which needs every frame's fields and, when
//! compressed, the compressed size) at [`SequenceWriter::finish`], then renames: a reader
//! never sees a half-written file.

mod header;
mod read;
mod write;

pub use header::{
    is_sequence_file, parse_transform, read_header, DataLocation, FrameInfo, SequenceHeader,
    Transform, MAX_HEADER_BYTES, MAX_HEADER_LINES, MAX_LINE_BYTES,
};
pub use read::{SequenceFrame, SequenceFrames, SequenceReader};
pub use write::{format_transform, sidecar_of, SequenceWriter};
