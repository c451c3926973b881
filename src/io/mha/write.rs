//! Writing sequence files (see the parent module).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::image::GrayView;
use crate::io::{temp_sibling, write_atomic};

/// The pixel file a sequence file named `path` is written with: `NAME.raw` (or
/// `NAME.zraw` when compressed) beside a `.mhd`; none for any other name (one `.mha`).
pub fn sidecar_of(path: &Path, compressed: bool) -> Option<PathBuf> {
    let mhd = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("mhd"));
    mhd.then(|| path.with_extension(if compressed { "zraw" } else { "raw" }))
}

/// Writes a sequence file frame by frame (see the module docs). `.mhd` writes the
/// pixels beside it as `.raw` (or `.zraw` when compressed); any other name one `.mha`.
/// The pixel file follows the header's policy, but for a link, which is refused (the
/// reader takes a pixel file beside its header only); a `.mhd` replaced takes its old
/// pixel file with it. What sonocal's reader
/// would refuse (a header past its limits) is not written.
pub struct SequenceWriter {
    path: PathBuf,
    width: usize,
    height: usize,
    compressed: bool,
    global: Vec<(String, String)>,
    frames: Vec<Vec<(String, String)>>,
    data_tmp: PathBuf,
    sink: Option<Sink>,
}

enum Sink {
    Raw(BufWriter<File>),
    Zlib(flate2::write::ZlibEncoder<BufWriter<File>>),
}

impl std::fmt::Debug for SequenceWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "SequenceWriter({}, {} frames)",
            self.path.display(),
            self.frames.len()
        )
    }
}

impl SequenceWriter {
    /// `global`: extra header keys (after the image keys PLUS writes).
    pub fn create(
        path: &Path,
        width: usize,
        height: usize,
        compressed: bool,
        global: Vec<(String, String)>,
    ) -> Result<Self> {
        // 0×0: frames without pixels (a tracker recorded on its own, as PLUS writes it).
        if (width == 0) != (height == 0) {
            return Err(Error::file(
                path,
                "a sequence file's frames have both sides, or none (a tracker's)",
            ));
        }
        let path = &crate::io::regular_target(path)?;
        let data_tmp = temp_sibling(&path.with_extension("pixels"));
        let f = File::create(&data_tmp).map_err(|e| Error::io(&data_tmp, e))?;
        let w = BufWriter::with_capacity(1 << 16, f);
        let sink = if compressed {
            Sink::Zlib(flate2::write::ZlibEncoder::new(
                w,
                flate2::Compression::fast(),
            ))
        } else {
            Sink::Raw(w)
        };
        Ok(SequenceWriter {
            path: path.to_path_buf(),
            width,
            height,
            compressed,
            global,
            frames: Vec::new(),
            data_tmp,
            sink: Some(sink),
        })
    }

    /// Appends a frame and its fields (`("ProbeToTrackerTransform", "…16 numbers…")`,
    /// `("Timestamp", "1.5")`, …).
    pub fn write_frame(&mut self, img: GrayView<'_>, fields: Vec<(String, String)>) -> Result<()> {
        if img.width != self.width || img.height != self.height {
            return Err(Error::file(
                &self.path,
                format!(
                    "frame {}: {}×{}, the sequence's frames are {}×{}",
                    self.frames.len(),
                    img.width,
                    img.height,
                    self.width,
                    self.height
                ),
            ));
        }
        for (k, v) in &fields {
            if k.contains(['=', '\n', '\r']) || v.contains(['\n', '\r']) || k.trim().is_empty() {
                return Err(Error::file(
                    &self.path,
                    format!(
                        "frame {}: field {k:?} cannot be written in a header",
                        self.frames.len()
                    ),
                ));
            }
        }
        let r = match self.sink.as_mut() {
            Some(Sink::Raw(w)) => w.write_all(img.data),
            Some(Sink::Zlib(z)) => z.write_all(img.data),
            None => Ok(()),
        };
        r.map_err(|e| Error::io(&self.data_tmp, e))?;
        self.frames.push(fields);
        Ok(())
    }

    /// Writes the header and moves everything in place.
    pub fn finish(mut self) -> Result<()> {
        self.finish_inner()
    }

    fn finish_inner(&mut self) -> Result<()> {
        let tmp = self.data_tmp.clone();
        let io = |e| Error::io(&tmp, e);
        let file = match self.sink.take() {
            Some(Sink::Raw(w)) => w.into_inner().map_err(|e| io(e.into_error()))?,
            Some(Sink::Zlib(z)) => {
                let w = z.finish().map_err(io)?;
                w.into_inner().map_err(|e| io(e.into_error()))?
            }
            None => return Err(Error::file(&self.path, "already finished")),
        };
        file.sync_all().map_err(io)?;
        let data_len = file.metadata().map_err(io)?.len();
        drop(file);
        let data_name = sidecar_of(&self.path, self.compressed);
        let header = self.header_text(data_len, data_name.as_deref());
        check_header(&self.path, &header)?;
        match data_name {
            Some(raw) => {
                // The pixel file the header being replaced named, if it is another.
                let old = super::read_header(&self.path)
                    .ok()
                    .and_then(|h| match h.data {
                        super::DataLocation::External(p) => Some(p),
                        super::DataLocation::Local { .. } => None,
                    });
                // The reader takes a pixel file beside its header only: a link is not
                // followed, nor replaced.
                if std::fs::symlink_metadata(&raw).is_ok_and(|m| !m.is_file()) {
                    return Err(Error::file(
                        &raw,
                        "the pixel file's name is taken by a link, a folder or a device: not replaced",
                    ));
                }
                let target = raw.clone();
                std::fs::rename(&self.data_tmp, &target).map_err(|e| Error::io(&raw, e))?;
                write_atomic(&self.path, header.as_bytes())?;
                if let Some(old) = old {
                    let same =
                        std::fs::canonicalize(&old).ok() == std::fs::canonicalize(&target).ok();
                    let beside = old.parent() == raw.parent();
                    if !same && beside && old.is_file() {
                        let _ = std::fs::remove_file(&old);
                    }
                }
                Ok(())
            }
            None => {
                let out = temp_sibling(&self.path);
                let r = (|| -> std::io::Result<()> {
                    let mut w = BufWriter::new(File::create(&out)?);
                    w.write_all(header.as_bytes())?;
                    std::io::copy(&mut File::open(&self.data_tmp)?, &mut w)?;
                    let f = w.into_inner().map_err(|e| e.into_error())?;
                    f.sync_all()?;
                    std::fs::rename(&out, &self.path)
                })();
                if let Err(e) = r {
                    let _ = std::fs::remove_file(&out);
                    return Err(Error::io(&self.path, e));
                }
                Ok(())
            }
        }
    }

    fn header_text(&self, data_len: u64, data_file: Option<&Path>) -> String {
        use std::fmt::Write as _;
        let mut h = String::new();
        let n = self.frames.len();
        let _ = writeln!(h, "ObjectType = Image");
        let _ = writeln!(h, "NDims = 3");
        let _ = writeln!(h, "AnatomicalOrientation = RAI");
        let _ = writeln!(h, "BinaryData = True");
        let _ = writeln!(h, "BinaryDataByteOrderMSB = False");
        let _ = writeln!(h, "CenterOfRotation = 0 0 0");
        let _ = writeln!(
            h,
            "CompressedData = {}",
            if self.compressed { "True" } else { "False" }
        );
        if self.compressed {
            let _ = writeln!(h, "CompressedDataSize = {data_len}");
        }
        let _ = writeln!(h, "DimSize = {} {} {n}", self.width, self.height);
        let _ = writeln!(h, "ElementType = MET_UCHAR");
        let _ = writeln!(h, "Offset = 0 0 0");
        let _ = writeln!(h, "TransformMatrix = 1 0 0 0 1 0 0 0 1");
        let fixed = [
            "ObjectType",
            "NDims",
            "AnatomicalOrientation",
            "BinaryData",
            "BinaryDataByteOrderMSB",
            "CenterOfRotation",
            "CompressedData",
            "CompressedDataSize",
            "DimSize",
            "ElementType",
            "Offset",
            "TransformMatrix",
            "ElementDataFile",
        ];
        for (k, v) in &self.global {
            if !fixed.contains(&k.as_str()) {
                let _ = writeln!(h, "{k} = {v}");
            }
        }
        for (i, fields) in self.frames.iter().enumerate() {
            for (k, v) in fields {
                let _ = writeln!(h, "Seq_Frame{i:04}_{k} = {v}");
            }
        }
        let name = data_file
            .and_then(|p| p.file_name())
            .map_or("LOCAL".to_string(), |n| n.to_string_lossy().into_owned());
        let _ = writeln!(h, "ElementDataFile = {name}");
        h
    }
}

impl Drop for SequenceWriter {
    /// Finished or abandoned, no temporary pixel file stays behind.
    fn drop(&mut self) {
        self.sink = None;
        let _ = std::fs::remove_file(&self.data_tmp);
    }
}

/// Refuses a header sonocal's reader would refuse (docs/formats.md, the limits): more
/// than [`super::MAX_HEADER_BYTES`] bytes, [`super::MAX_HEADER_LINES`] lines or a line
/// longer than [`super::MAX_LINE_BYTES`].
fn check_header(path: &Path, header: &str) -> Result<()> {
    let lines = header.lines().count();
    let longest = header.lines().map(str::len).max().unwrap_or(0);
    let why = if header.len() as u64 > super::MAX_HEADER_BYTES {
        Some(format!(
            "its header would be {} bytes, more than the {} MiB a sequence file's reader takes",
            header.len(),
            super::MAX_HEADER_BYTES >> 20
        ))
    } else if lines > super::MAX_HEADER_LINES {
        Some(format!(
            "its header would be {lines} lines, more than the {} a reader takes",
            super::MAX_HEADER_LINES
        ))
    } else if longest > super::MAX_LINE_BYTES {
        Some(format!(
            "a header line would be {longest} bytes, more than the {} MiB a reader takes",
            super::MAX_LINE_BYTES >> 20
        ))
    } else {
        None
    };
    match why {
        Some(w) => Err(Error::file(path, format!("not written: {w}"))),
        None => Ok(()),
    }
}

/// A transform as PLUS writes it: 16 numbers, row-major.
pub fn format_transform(m: &nalgebra::Matrix4<f64>) -> String {
    let mut s = String::new();
    for r in 0..4 {
        for c in 0..4 {
            if !s.is_empty() {
                s.push(' ');
            }
            s.push_str(&format!("{}", m[(r, c)]));
        }
    }
    s
}
