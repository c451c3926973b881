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
        Self::from_header(read_header(path)?)
    }

    /// A reader at frame 0 of a file whose header is already read and checked.
    pub fn from_header(header: SequenceHeader) -> Result<Self> {
        let path = header.path.clone();
        let (file_path, offset) = match &header.data {
            DataLocation::Local { offset } => (path.clone(), *offset),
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

impl SequenceReader {
    /// The index of the frame [`SequenceReader::next_frame`] reads next.
    pub fn position(&self) -> usize {
        self.next
    }

    /// Frame `index`, reading past the frames before it (`index` must not be behind
    /// [`SequenceReader::position`]).
    pub fn frame_at(&mut self, index: usize) -> Result<SequenceFrame> {
        if index < self.next || index >= self.header.frames {
            return Err(Error::file(
                &self.header.path,
                format!(
                    "frame {index}: not ahead of this reader (at frame {} of {})",
                    self.next, self.header.frames
                ),
            ));
        }
        while self.next < index {
            self.next_frame().transpose()?;
        }
        match self.next_frame() {
            Some(f) => f,
            None => Err(Error::file(
                &self.header.path,
                format!("frame {index}: the pixel data ended before it"),
            )),
        }
    }
}

/// A sequence file's frames read in place, by index, from several threads: a few readers
/// are kept at their positions, and a frame is read by the one furthest along that has not
/// passed it (a file read in order, or in a few runs in order, is inflated about once).
pub struct SequenceFrames {
    header: SequenceHeader,
    readers: std::sync::Mutex<Vec<SequenceReader>>,
}

/// Readers kept per file: one per core that reads it in order, and one spare.
const KEPT_READERS: usize = 4;

impl std::fmt::Debug for SequenceFrames {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SequenceFrames({})", self.header.path.display())
    }
}

impl SequenceFrames {
    /// Frames of a file whose header is read and checked.
    pub fn new(header: SequenceHeader) -> Self {
        SequenceFrames {
            header,
            readers: std::sync::Mutex::new(Vec::new()),
        }
    }

    pub fn path(&self) -> &Path {
        &self.header.path
    }

    /// The file's header, as read and checked.
    pub fn header(&self) -> &SequenceHeader {
        &self.header
    }

    /// The pixels of frame `index`.
    pub fn frame(&self, index: usize) -> Result<GrayImage> {
        let taken = {
            let mut pool = self
                .readers
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            let best = pool
                .iter()
                .enumerate()
                .filter(|(_, r)| r.position() <= index)
                .max_by_key(|(_, r)| r.position())
                .map(|(i, _)| i);
            best.map(|i| pool.swap_remove(i))
        };
        let mut reader = match taken {
            Some(r) => r,
            None => SequenceReader::from_header(self.header.clone())?,
        };
        let frame = reader.frame_at(index)?;
        let mut pool = self
            .readers
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if pool.len() >= KEPT_READERS {
            // Keep the readers furthest along: the one behind every other is the least use.
            if let Some((i, _)) = pool.iter().enumerate().min_by_key(|(_, r)| r.position()) {
                pool.swap_remove(i);
            }
        }
        pool.push(reader);
        Ok(frame.image)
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
