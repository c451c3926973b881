//! Reading a sequence file's frames one at a time ([`SequenceReader`]): the header
//! checked first ([`super::read_header`]), then each frame inflated or read as it is asked for.

use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;

use crate::error::{Error, Result};
use crate::image::GrayImage;

use super::header::{read_header, DataLocation, FrameInfo, SequenceHeader};

/// One frame read from a sequence file.
#[derive(Debug, Clone)]
pub struct SequenceFrame {
    pub info: FrameInfo,
    pub image: GrayImage,
}

/// Reads a sequence file's frames one at a time (one frame of pixels in memory).
pub struct SequenceReader {
    header: SequenceHeader,
    source: Box<dyn Read + Send>,
    next: usize,
    failed: bool,
}

impl std::fmt::Debug for SequenceReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "SequenceReader({}, frame {} of {})",
            self.header.path.display(),
            self.next,
            self.header.frames
        )
    }
}

impl SequenceReader {
    pub fn open(path: &Path) -> Result<Self> {
        let header = read_header(path)?;
        let (file_path, offset) = match &header.data {
            DataLocation::Local { offset } => (path.to_path_buf(), *offset),
            DataLocation::External(p) => (p.clone(), 0),
        };
        let mut file =
            crate::io::open_regular(&file_path, u64::MAX, "a sequence file's pixel data")?;
        file.seek(SeekFrom::Start(offset))
            .map_err(|e| Error::io(&file_path, e))?;
        let raw = BufReader::with_capacity(1 << 16, file);
        let source: Box<dyn Read + Send> = if header.compressed {
            Box::new(flate2::read::ZlibDecoder::new(raw))
        } else {
            Box::new(raw)
        };
        Ok(SequenceReader {
            header,
            source,
            next: 0,
            failed: false,
        })
    }

    pub fn header(&self) -> &SequenceHeader {
        &self.header
    }

    /// The next frame, or `None` after the last (or after an error).
    pub fn next_frame(&mut self) -> Option<Result<SequenceFrame>> {
        if self.failed || self.next >= self.header.frames {
            return None;
        }
        let i = self.next;
        let mut data = vec![0u8; self.header.frame_bytes()];
        if let Err(e) = read_full(&mut self.source, &mut data) {
            self.failed = true;
            let what = if self.header.compressed {
                "the compressed pixel stream"
            } else {
                "the pixel data"
            };
            let msg = match e {
                Short(got) => format!(
                    "frame {i} of {}: {what} ends after {got} of its {} bytes (truncated)",
                    self.header.frames,
                    data.len()
                ),
                Failed(e) => format!(
                    "frame {i} of {}: {what} does not {}: {e}",
                    self.header.frames,
                    if self.header.compressed {
                        "inflate"
                    } else {
                        "read"
                    }
                ),
            };
            return Some(Err(Error::file(&self.header.path, msg)));
        }
        self.next += 1;
        if self.next == self.header.frames && self.header.compressed {
            // Nothing may follow the last frame in the stream.
            let mut extra = [0u8; 1];
            match self.source.read(&mut extra) {
                Ok(0) => {}
                Ok(_) => {
                    self.failed = true;
                    return Some(Err(Error::file(
                        &self.header.path,
                        format!(
                            "the compressed pixel stream holds more than DimSize's {} frames: the header disagrees with its data",
                            self.header.frames
                        ),
                    )));
                }
                Err(e) => {
                    self.failed = true;
                    return Some(Err(Error::file(
                        &self.header.path,
                        format!(
                            "after the last frame, the compressed stream does not inflate: {e}"
                        ),
                    )));
                }
            }
        }
        let image = GrayImage {
            width: self.header.width,
            height: self.header.height,
            data,
        };
        Some(Ok(SequenceFrame {
            info: self.header.frame_info[i].clone(),
            image,
        }))
    }
}

impl Iterator for SequenceReader {
    type Item = Result<SequenceFrame>;
    fn next(&mut self) -> Option<Self::Item> {
        self.next_frame()
    }
}

enum ReadFail {
    Short(usize),
    Failed(std::io::Error),
}
use ReadFail::{Failed, Short};

fn read_full(r: &mut dyn Read, buf: &mut [u8]) -> std::result::Result<(), ReadFail> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => return Err(Short(got)),
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Err(Short(got)),
            Err(e) => return Err(Failed(e)),
        }
    }
    Ok(())
}
