//! A sequence file's header, parsed and checked whole before any pixel is read (every
//! transform 16 finite numbers, the frame indices within `DimSize`, the data's size
//! against the header): [`read_header`] and what it returns.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// A header longer than this is not a sequence file (PLUS writes ~1 KiB a frame).
pub const MAX_HEADER_BYTES: u64 = 128 << 20;
/// Nor one of more lines than this (~12 a frame: 150 000 frames); each line is kept
/// parsed, so the count, not the bytes, bounds the memory of a header of short lines.
pub const MAX_HEADER_LINES: usize = 2_000_000;
/// Nor is one with a line longer than this.
pub const MAX_LINE_BYTES: usize = 1 << 20;

/// One per-frame transform: row-major 4×4, mm; `ok` is its `…TransformStatus`
/// (absent counts as OK, as PLUS writes it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform {
    pub matrix: [f64; 16],
    pub ok: bool,
}

impl Transform {
    pub fn to_matrix(&self) -> nalgebra::Matrix4<f64> {
        nalgebra::Matrix4::from_row_slice(&self.matrix)
    }
}

/// One frame's fields.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameInfo {
    pub index: usize,
    pub timestamp_s: Option<f64>,
    /// `ImageStatus` absent or OK; a frame marked INVALID is not to be used.
    pub image_ok: bool,
    /// By name without the `Transform` suffix: `ProbeToTracker`, `ReferenceToTracker`, …
    pub transforms: BTreeMap<String, Transform>,
    /// Every field as written, by name without the `Seq_FrameNNNN_` prefix.
    pub fields: BTreeMap<String, String>,
}

impl FrameInfo {
    pub fn transform(&self, name: &str) -> Option<&Transform> {
        self.transforms.get(name)
    }
}

/// Where the pixels are.
#[derive(Debug, Clone, PartialEq)]
pub enum DataLocation {
    /// In the header's own file, from this byte on.
    Local { offset: u64 },
    /// In another file (`.mhd` + `.raw`), from its start.
    External(PathBuf),
}

/// A parsed, checked header.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceHeader {
    pub path: PathBuf,
    pub width: usize,
    pub height: usize,
    pub frames: usize,
    pub compressed: bool,
    pub compressed_size: Option<u64>,
    /// `ElementSpacing` (mm per pixel when the writer knew it; PLUS writes 1 1 1).
    pub spacing: [f64; 3],
    /// `UltrasoundImageOrientation` (PLUS: `MF`, `MFA`, …), when present.
    pub orientation: Option<String>,
    pub data: DataLocation,
    /// Every key that is not a per-frame field, in order.
    pub global: Vec<(String, String)>,
    pub frame_info: Vec<FrameInfo>,
}

impl SequenceHeader {
    pub fn frame_bytes(&self) -> usize {
        self.width * self.height
    }

    /// A global key's value.
    pub fn get(&self, key: &str) -> Option<&str> {
        self.global
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }
}

/// True for names this module reads: `.mha`, `.mhd` (any case, `.igs.mha` included).
pub fn is_sequence_file(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("mha") || e.eq_ignore_ascii_case("mhd"))
}

fn parse_bool(path: &Path, line: usize, key: &str, v: &str) -> Result<bool> {
    match v.to_ascii_lowercase().as_str() {
        "true" | "1" => Ok(true),
        "false" | "0" => Ok(false),
        _ => Err(Error::line(
            path,
            line,
            format!("{key} = {v}: True or False expected"),
        )),
    }
}

/// `Seq_Frame0012_ProbeToTrackerTransform` → (12, "ProbeToTrackerTransform").
fn frame_key(key: &str) -> Option<(&str, &str)> {
    let rest = key.strip_prefix("Seq_Frame")?;
    let digits = rest.bytes().take_while(u8::is_ascii_digit).count();
    if digits == 0 {
        return None;
    }
    let name = rest[digits..].strip_prefix('_')?;
    Some((&rest[..digits], name))
}

/// The numbers of a transform value; an error says how many there were.
pub fn parse_transform(value: &str) -> std::result::Result<[f64; 16], String> {
    let nums: Vec<&str> = value.split_whitespace().collect();
    if nums.len() != 16 {
        return Err(format!("{} numbers, 16 expected", nums.len()));
    }
    let mut m = [0.0; 16];
    for (slot, n) in m.iter_mut().zip(&nums) {
        *slot = n
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("{n:?} is not a finite number"))?;
    }
    Ok(m)
}

/// Reads and checks the header of the sequence file at `path`.
pub fn read_header(path: &Path) -> Result<SequenceHeader> {
    let file = crate::io::open_regular(path, u64::MAX, "a sequence file")?;
    let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut r = BufReader::new(file);
    let mut global: Vec<(String, String)> = Vec::new();
    let mut per_frame: Vec<(usize, usize, String, String)> = Vec::new(); // line, frame, name, value
    let mut offset: u64 = 0;
    let mut line_no = 0usize;
    let mut data_file: Option<String> = None;
    let mut buf: Vec<u8> = Vec::new();
    while data_file.is_none() {
        buf.clear();
        let n = (&mut r)
            .take(MAX_LINE_BYTES as u64 + 1)
            .read_until(b'\n', &mut buf)
            .map_err(|e| Error::io(path, e))?;
        line_no += 1;
        if line_no > MAX_HEADER_LINES {
            return Err(Error::file(
                path,
                format!("header of more than {MAX_HEADER_LINES} lines: not a sequence file"),
            ));
        }
        if n == 0 {
            return Err(Error::file(
                path,
                "the header ends without an ElementDataFile line: not a MetaImage file, or truncated",
            ));
        }
        if n > MAX_LINE_BYTES {
            return Err(Error::line(path, line_no, "header line longer than 1 MiB"));
        }
        offset += n as u64;
        if offset > MAX_HEADER_BYTES {
            return Err(Error::file(
                path,
                "header longer than 128 MiB: not a sequence file",
            ));
        }
        let text = std::str::from_utf8(&buf)
            .map_err(|_| Error::line(path, line_no, "header line is not text"))?;
        let text = text.trim_end_matches(['\n', '\r']);
        if text.trim().is_empty() {
            continue;
        }
        let Some((k, v)) = text.split_once('=') else {
            return Err(Error::line(
                path,
                line_no,
                format!("{text:?}: \"Key = Value\" expected"),
            ));
        };
        let (k, v) = (k.trim(), v.trim());
        if k == "ElementDataFile" {
            data_file = Some(v.to_string());
        } else if let Some((idx, name)) = frame_key(k) {
            let idx: usize = idx
                .parse()
                .map_err(|_| Error::line(path, line_no, format!("{k}: frame index too large")))?;
            per_frame.push((line_no, idx, name.to_string(), v.to_string()));
        } else {
            global.push((k.to_string(), v.to_string()));
        }
    }
    let get = |key: &str| {
        global
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    };

    if let Some(t) = get("ObjectType") {
        if t != "Image" {
            return Err(Error::file(
                path,
                format!("ObjectType = {t}: Image expected"),
            ));
        }
    }
    let element = get("ElementType").ok_or_else(|| Error::file(path, "no ElementType"))?;
    if element != "MET_UCHAR" {
        return Err(Error::file(
            path,
            format!("ElementType = {element}: only 8-bit frames (MET_UCHAR) are read"),
        ));
    }
    if let Some(c) = get("ElementNumberOfChannels") {
        if c != "1" {
            return Err(Error::file(
                path,
                format!("ElementNumberOfChannels = {c}: only single-channel frames are read"),
            ));
        }
    }
    if let Some(b) = get("BinaryData") {
        if !parse_bool(path, 0, "BinaryData", b)? {
            return Err(Error::file(
                path,
                "BinaryData = False: text pixel data is not read",
            ));
        }
    }
    let dims_text = get("DimSize").ok_or_else(|| Error::file(path, "no DimSize"))?;
    let dims: Vec<usize> = dims_text
        .split_whitespace()
        .map(|d| d.parse::<usize>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| {
            Error::file(
                path,
                format!("DimSize = {dims_text}: whole numbers expected"),
            )
        })?;
    let ndims = match get("NDims") {
        Some(n) => n
            .parse::<usize>()
            .map_err(|_| Error::file(path, format!("NDims = {n}: a whole number expected")))?,
        None => dims.len(),
    };
    if ndims != dims.len() {
        return Err(Error::file(
            path,
            format!("NDims = {ndims} but DimSize has {} numbers", dims.len()),
        ));
    }
    let (width, height, frames) = match dims.as_slice() {
        [w, h] => (*w, *h, 1),
        [w, h, n] => (*w, *h, *n),
        _ => {
            return Err(Error::file(
                path,
                format!("DimSize = {dims_text}: width height [frames] expected"),
            ))
        }
    };
    // PLUS records a tracker on its own as frames without pixels (`DimSize = 0 0 N`,
    // a byte of filler each): their fields are all they hold. Each such frame must have a
    // field (a count of lines read bounds what is kept for them).
    let empty = width == 0 || height == 0;
    if empty && frames > per_frame.len() {
        return Err(Error::file(
            path,
            format!(
                "DimSize = {dims_text}: {frames} frames without pixels but {} per-frame fields",
                per_frame.len()
            ),
        ));
    }
    let frame_bytes = width
        .checked_mul(height)
        .filter(|&b| b <= crate::io::png::MAX_PIXELS)
        .ok_or_else(|| {
            Error::file(
                path,
                format!(
                    "DimSize = {dims_text}: frames of more than {} Mi pixels are not read",
                    crate::io::png::MAX_PIXELS >> 20
                ),
            )
        })?;
    let total = (frame_bytes as u64)
        .checked_mul(frames as u64)
        .ok_or_else(|| Error::file(path, format!("DimSize = {dims_text}: too large")))?;
    let compressed = match get("CompressedData") {
        Some(v) => parse_bool(path, 0, "CompressedData", v)?,
        None => false,
    };
    let compressed_size = match get("CompressedDataSize") {
        Some(v) => Some(v.parse::<u64>().map_err(|_| {
            Error::file(
                path,
                format!("CompressedDataSize = {v}: a whole number expected"),
            )
        })?),
        None => None,
    };
    let spacing = match get("ElementSpacing") {
        Some(v) => {
            let s: Vec<f64> = v
                .split_whitespace()
                .filter_map(|x| x.parse::<f64>().ok())
                .filter(|x| x.is_finite() && *x > 0.0)
                .collect();
            match s.as_slice() {
                [a, b] => [*a, *b, 1.0],
                [a, b, c, ..] => [*a, *b, *c],
                _ => {
                    return Err(Error::file(
                        path,
                        format!("ElementSpacing = {v}: positive numbers expected"),
                    ))
                }
            }
        }
        None => [1.0, 1.0, 1.0],
    };

    // The pixels: here or in another file; their size must agree with the header.
    let data_file = data_file.unwrap_or_default();
    let (data, available) = if data_file == "LOCAL" {
        (
            DataLocation::Local { offset },
            file_len.saturating_sub(offset),
        )
    } else if data_file.is_empty() || data_file.contains(' ') || data_file == "LIST" {
        return Err(Error::file(
            path,
            format!("ElementDataFile = {data_file}: LOCAL or one file name expected"),
        ));
    } else {
        // The same rule as a dataset's frame files: a name inside the header's folder
        // (no folder part, no `..`), a regular file that does not lead out of it.
        let name = Path::new(&data_file);
        let plain = name.components().count() == 1
            && matches!(
                name.components().next(),
                Some(std::path::Component::Normal(_))
            );
        if !plain {
            return Err(Error::file(
                path,
                format!(
                    "ElementDataFile = {}: the pixel file must be a file name beside the header (no folder, no ..)",
                    crate::error::shown(&data_file)
                ),
            ));
        }
        let folder = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let p = folder.join(name);
        let m = std::fs::metadata(&p)
            .map_err(|e| Error::file(path, format!("ElementDataFile {}: {e}", p.display())))?;
        if !m.is_file() {
            return Err(Error::file(
                path,
                format!(
                    "ElementDataFile {}: not a regular file (a folder, a device or a pipe)",
                    p.display()
                ),
            ));
        }
        let inside = match (std::fs::canonicalize(&p), std::fs::canonicalize(&folder)) {
            (Ok(real), Ok(dir)) => real.parent() == Some(dir.as_path()),
            _ => false,
        };
        if !inside {
            return Err(Error::file(
                path,
                format!(
                    "ElementDataFile {} leads out of the header's folder (a symbolic link): refused",
                    p.display()
                ),
            ));
        }
        (DataLocation::External(p), m.len())
    };
    if compressed {
        // zlib inflates at most ~1032:1: a header asking for more is lying (and must not
        // make the reader reserve per-frame records for it).
        if total > available.saturating_mul(1100).saturating_add(1 << 16) {
            return Err(Error::file(
                path,
                format!("DimSize {width}×{height}×{frames} needs {total} bytes of pixels; {available} compressed bytes cannot hold them (the header disagrees with its data)"),
            ));
        }
        if let Some(c) = compressed_size {
            if c != available {
                return Err(Error::file(
                    path,
                    format!("CompressedDataSize = {c} but {available} bytes of data follow the header (truncated, or the header disagrees with its data)"),
                ));
            }
        }
    } else if available != total && !empty {
        return Err(Error::file(
            path,
            format!(
                "DimSize {width}×{height}×{frames} needs {total} bytes of pixels but {available} follow the header ({})",
                if available < total { "truncated" } else { "the header disagrees with its data" }
            ),
        ));
    }

    // Per-frame fields, every transform checked now (before anything is read or written).
    let mut frame_info: Vec<FrameInfo> = (0..frames)
        .map(|index| FrameInfo {
            index,
            image_ok: true,
            ..FrameInfo::default()
        })
        .collect();
    let mut statuses: Vec<(usize, usize, String, String)> = Vec::new();
    for (line, idx, name, value) in per_frame {
        let Some(f) = frame_info.get_mut(idx) else {
            return Err(Error::line(
                path,
                line,
                format!("Seq_Frame{idx:04}_{name}: frame {idx} but DimSize has {frames} frames"),
            ));
        };
        if let Some(t) = name.strip_suffix("TransformStatus") {
            statuses.push((line, idx, t.to_string(), value.clone()));
        } else if let Some(t) = name.strip_suffix("Transform") {
            let m = parse_transform(&value)
                .map_err(|msg| Error::line(path, line, format!("frame {idx}: {name}: {msg}")))?;
            f.transforms.insert(
                t.to_string(),
                Transform {
                    matrix: m,
                    ok: true,
                },
            );
        } else if name == "Timestamp" {
            let t = value
                .parse::<f64>()
                .ok()
                .filter(|t| t.abs() <= crate::recording::MAX_TIMESTAMP_S);
            f.timestamp_s = Some(t.ok_or_else(|| {
                Error::line(
                    path,
                    line,
                    format!(
                        "frame {idx}: Timestamp = {}: not a number within ±{:e} s",
                        crate::error::shown(&value),
                        crate::recording::MAX_TIMESTAMP_S
                    ),
                )
            })?);
        } else if name == "ImageStatus" {
            f.image_ok = status_ok(&value).ok_or_else(|| {
                Error::line(
                    path,
                    line,
                    format!("frame {idx}: ImageStatus = {value}: OK or INVALID expected"),
                )
            })?;
        }
        f.fields.insert(name, value);
    }
    for (line, idx, t, value) in statuses {
        let ok = status_ok(&value).ok_or_else(|| {
            Error::line(
                path,
                line,
                format!("frame {idx}: {t}TransformStatus = {value}: OK or INVALID expected"),
            )
        })?;
        match frame_info[idx].transforms.get_mut(&t) {
            Some(tr) => tr.ok = ok,
            None if !ok => {} // INVALID with no matrix: nothing to use anyway
            None => {
                return Err(Error::line(
                    path,
                    line,
                    format!("frame {idx}: {t}TransformStatus = OK but no {t}Transform"),
                ))
            }
        }
    }
    let orientation = get("UltrasoundImageOrientation").map(str::to_string);
    Ok(SequenceHeader {
        path: path.to_path_buf(),
        width,
        height,
        frames,
        compressed,
        compressed_size,
        spacing,
        orientation,
        data,
        global,
        frame_info,
    })
}

fn status_ok(v: &str) -> Option<bool> {
    match v {
        "OK" => Some(true),
        "INVALID" => Some(false),
        _ => None,
    }
}
