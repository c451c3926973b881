//! Reading and writing the dataset folder (docs/formats.md).
//!
//! Reading checks everything that is cheap to check up front (every key, every CSV
//! row, that every listed frame exists and has a tracker pose within reach, timestamp
//! order); pixels are read later, one frame at a time, by [`load_frame`], which checks
//! the PNG's format and size.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{shown_number, Error, Result};
use crate::geometry::{check_quaternion, ImageGeometry, Pose, QuatCheck};
use crate::image::GrayImage;
use crate::io::{limits, read_text};
use crate::recording::{
    Dataset, DatasetMeta, FrameEntry, FrameSource, PoseSample, Truth, DEFAULT_BALL_RADIUS_MM,
    DEFAULT_MAX_POSE_GAP_S, MAX_BALL_RADIUS_MM,
};

pub const FORMAT: &str = "sonocal-dataset/1";
/// Bounds that keep a hostile file from asking for absurd allocations.
pub const MAX_FRAMES_PER_CYCLE: u32 = 100_000;
pub const MAX_FRAME_INDEX: u32 = 100_000_000;
/// The largest coordinate, length or pixel offset dataset.json may give (100 m).
pub use crate::geometry::MAX_COORDINATE_MM;
/// The most millimetres per pixel and the thickest beam (mm), the fastest frame rate (1/s)
/// and the longest pose gap (s) dataset.json may give.
pub const MAX_MM_PER_PX: f64 = 10.0;
pub const MAX_PROBE_THICKNESS_MM: f64 = 100.0;
pub const MAX_FPS: f64 = 100_000.0;
pub const MAX_POSE_GAP_S: f64 = 3_600.0;
pub const FRAMES_HEADER: &str = "sequence,frame,timestamp_s,file";
pub const POSES_HEADER: &str = "sequence,timestamp_s,qw,qx,qy,qz,tx,ty,tz";

#[derive(Debug, Serialize, Deserialize)]
struct MetaFile {
    format: String,
    image: ImageFile,
    bracket_origin_in_tracker_mm: [f64; 3],
    bracket_to_breast_translation_mm: [f64; 3],
    markers_mm: MarkersFile,
    fps: f64,
    frames_per_cycle: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    max_pose_gap_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    ball_radius_mm: Option<serde_json::Value>,
}

#[derive(Debug, Serialize, Deserialize)]
struct ImageFile {
    width: u32,
    height: u32,
    mm_per_px: [f64; 2],
    origin_px: [f64; 2],
    probe_thickness_mm: f64,
}

#[derive(Debug, Serialize, Deserialize)]
struct MarkersFile {
    c1: Vec<[f64; 3]>,
    c2: Vec<[f64; 3]>,
}

/// Parses and checks `dataset.json`.
pub fn parse_meta(path: &Path, text: &str) -> Result<DatasetMeta> {
    // The path of the value that is wrong (`image.width`, `markers_mm.c1[2]`), whatever
    // the file's layout: serde_json's line alone names nothing in a one-line file.
    let de = &mut serde_json::Deserializer::from_str(text);
    let m: MetaFile = serde_path_to_error::deserialize(de).map_err(|e| {
        let field = e.path().to_string();
        let e = e.into_inner();
        let msg = e.to_string();
        // serde_json appends " at line L column C"; put the line first, as every other error does.
        let (what, at) = match msg.rfind(" at line ") {
            Some(i) => (msg[..i].to_string(), Some(msg[i + 4..].to_string())),
            None => (msg.clone(), None),
        };
        let what = if field.is_empty() || field == "." {
            what
        } else {
            format!("field `{field}`: {what}")
        };
        match at {
            Some(at) if e.line() > 0 => Error::line(path, e.line(), format!("{what} ({at})")),
            _ => Error::file(path, what),
        }
    })?;
    let bad = |field: &str, why: &str| Error::file(path, format!("field `{field}`: {why}"));
    if m.format != FORMAT {
        return Err(bad(
            "format",
            &format!("is {:?}, expected {FORMAT:?}", m.format),
        ));
    }
    // Finite, and within what a rig can be (coordinates within ±MAX_COORDINATE_MM): a
    // finite but absurd geometry (1e308 mm) would calibrate into NaN.
    let finite = |field: &str, xs: &[f64]| -> Result<()> {
        if !xs.iter().all(|x| x.is_finite()) {
            Err(bad(field, "must be finite numbers"))
        } else if xs.iter().any(|x| x.abs() > MAX_COORDINATE_MM) {
            Err(bad(
                field,
                &format!("must be within ±{MAX_COORDINATE_MM} (mm or px)"),
            ))
        } else {
            Ok(())
        }
    };
    if m.image.width == 0 || m.image.height == 0 || m.image.width > 16384 || m.image.height > 16384
    {
        return Err(bad("image.width/height", "must be between 1 and 16384"));
    }
    if m.image.width as usize * m.image.height as usize > crate::io::png::MAX_PIXELS {
        return Err(bad(
            "image.width/height",
            &format!(
                "{}×{} is more than the {} Mi pixels a frame may have",
                m.image.width,
                m.image.height,
                crate::io::png::MAX_PIXELS >> 20
            ),
        ));
    }
    finite("image.mm_per_px", &m.image.mm_per_px)?;
    if m.image
        .mm_per_px
        .iter()
        .any(|&k| k <= 0.0 || k > MAX_MM_PER_PX)
    {
        return Err(bad(
            "image.mm_per_px",
            &format!(
                "must be above 0 and at most {MAX_MM_PER_PX} (millimetres per pixel, never α)"
            ),
        ));
    }
    finite("image.origin_px", &m.image.origin_px)?;
    finite("image.probe_thickness_mm", &[m.image.probe_thickness_mm])?;
    if m.image.probe_thickness_mm <= 0.0 || m.image.probe_thickness_mm > MAX_PROBE_THICKNESS_MM {
        return Err(bad(
            "image.probe_thickness_mm",
            &format!("must be above 0 and at most {MAX_PROBE_THICKNESS_MM} mm"),
        ));
    }
    finite(
        "bracket_origin_in_tracker_mm",
        &m.bracket_origin_in_tracker_mm,
    )?;
    finite(
        "bracket_to_breast_translation_mm",
        &m.bracket_to_breast_translation_mm,
    )?;
    for (name, list) in [
        ("markers_mm.c1", &m.markers_mm.c1),
        ("markers_mm.c2", &m.markers_mm.c2),
    ] {
        if list.is_empty() || list.len() > 8 {
            return Err(bad(name, "must list 1 to 8 markers"));
        }
        finite(name, &list.concat())?;
    }
    if !(m.fps.is_finite() && m.fps > 0.0 && m.fps <= MAX_FPS) {
        return Err(bad(
            "fps",
            &format!("must be above 0 and at most {MAX_FPS}"),
        ));
    }
    if m.frames_per_cycle == 0 || m.frames_per_cycle > MAX_FRAMES_PER_CYCLE {
        return Err(bad(
            "frames_per_cycle",
            &format!("must be between 1 and {MAX_FRAMES_PER_CYCLE}"),
        ));
    }
    let gap = m.max_pose_gap_s.unwrap_or(DEFAULT_MAX_POSE_GAP_S);
    if !(gap.is_finite() && gap > 0.0 && gap <= MAX_POSE_GAP_S) {
        return Err(bad(
            "max_pose_gap_s",
            &format!("must be above 0 and at most {MAX_POSE_GAP_S} s"),
        ));
    }
    let radius = match &m.ball_radius_mm {
        None => DEFAULT_BALL_RADIUS_MM,
        Some(v) => match v.as_f64() {
            Some(r) if r > 0.0 && r <= MAX_BALL_RADIUS_MM => r,
            _ => {
                return Err(bad(
                    "ball_radius_mm",
                    &format!(
                        "is {v}; it must be a number above 0 and at most {MAX_BALL_RADIUS_MM} (mm)"
                    ),
                ))
            }
        },
    };
    // The balls as the detector sees them: at least half a pixel, at most 128 pixels in
    // radius along each image axis.
    for (k, axis) in ["u", "v"].iter().enumerate() {
        let r = radius / m.image.mm_per_px[k];
        if !(crate::detect::markers::MIN_RADIUS_PX..=crate::detect::markers::MAX_RADIUS_PX)
            .contains(&r)
        {
            return Err(bad(
                "image.mm_per_px",
                &format!(
                    "makes a ball of radius {} mm {} px along {axis}; the detector sees balls of {} to {} px",
                    shown_number(radius),
                    shown_number(r),
                    crate::detect::markers::MIN_RADIUS_PX,
                    crate::detect::markers::MAX_RADIUS_PX
                ),
            ));
        }
    }
    // Steel balls cannot overlap: two markers of a curve closer than a diameter are a
    // typing error (a repeated row), and would make the curve's identities ambiguous.
    for (name, list) in [("c1", &m.markers_mm.c1), ("c2", &m.markers_mm.c2)] {
        for (i, a) in list.iter().enumerate() {
            for (j, b) in list.iter().enumerate().skip(i + 1) {
                let d =
                    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
                if d < 2.0 * radius {
                    return Err(bad(
                        &format!("markers_mm.{name}"),
                        &format!(
                            "markers {} and {} are {d:.3} mm apart; balls of radius {} mm are at least {} mm apart",
                            i + 1,
                            j + 1,
                            shown_number(radius),
                            shown_number(2.0 * radius)
                        ),
                    ));
                }
            }
        }
    }
    Ok(DatasetMeta {
        image: ImageGeometry {
            width: m.image.width,
            height: m.image.height,
            mm_per_px: m.image.mm_per_px,
            origin_px: m.image.origin_px,
            probe_thickness_mm: m.image.probe_thickness_mm,
        },
        bracket_origin_in_tracker_mm: m.bracket_origin_in_tracker_mm,
        bracket_to_breast_translation_mm: m.bracket_to_breast_translation_mm,
        markers_mm: [m.markers_mm.c1, m.markers_mm.c2],
        fps: m.fps,
        frames_per_cycle: m.frames_per_cycle,
        max_pose_gap_s: gap,
        ball_radius_mm: radius,
    })
}

pub fn meta_json(meta: &DatasetMeta) -> String {
    let m = MetaFile {
        format: FORMAT.into(),
        image: ImageFile {
            width: meta.image.width,
            height: meta.image.height,
            mm_per_px: meta.image.mm_per_px,
            origin_px: meta.image.origin_px,
            probe_thickness_mm: meta.image.probe_thickness_mm,
        },
        bracket_origin_in_tracker_mm: meta.bracket_origin_in_tracker_mm,
        bracket_to_breast_translation_mm: meta.bracket_to_breast_translation_mm,
        markers_mm: MarkersFile {
            c1: meta.markers_mm[0].clone(),
            c2: meta.markers_mm[1].clone(),
        },
        fps: meta.fps,
        frames_per_cycle: meta.frames_per_cycle,
        max_pose_gap_s: (meta.max_pose_gap_s != DEFAULT_MAX_POSE_GAP_S)
            .then_some(meta.max_pose_gap_s),
        ball_radius_mm: Some(serde_json::json!(meta.ball_radius_mm)),
    };
    serde_json::to_string_pretty(&m).unwrap_or_default()
}

/// Non-empty data lines after the header, with their 1-based line numbers.
fn csv_rows<'a>(path: &Path, text: &'a str, header: &str) -> Result<Vec<(usize, Vec<&'a str>)>> {
    let mut lines = text.lines().enumerate();
    let first = lines
        .next()
        .map(|(_, l)| l.trim().trim_start_matches('\u{feff}'))
        .unwrap_or("");
    let norm: String = first
        .split(',')
        .map(str::trim)
        .collect::<Vec<_>>()
        .join(",");
    if norm != header {
        return Err(Error::line(
            path,
            1,
            format!("header is {first:?}, expected {header:?}"),
        ));
    }
    let n = header.split(',').count();
    let mut rows = Vec::new();
    for (i, line) in lines {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        if cells.len() != n {
            return Err(Error::line(
                path,
                i + 1,
                format!("{} fields, expected {n} ({header})", cells.len()),
            ));
        }
        rows.push((i + 1, cells));
    }
    Ok(rows)
}

fn parse_num<T: std::str::FromStr>(path: &Path, line: usize, field: &str, s: &str) -> Result<T> {
    s.parse().map_err(|_| {
        Error::line(
            path,
            line,
            format!("field `{field}`: {s:?} is not a valid number"),
        )
    })
}

fn parse_f64(path: &Path, line: usize, field: &str, s: &str) -> Result<f64> {
    let x: f64 = parse_num(path, line, field, s)?;
    if !x.is_finite() {
        return Err(Error::line(
            path,
            line,
            format!("field `{field}` is {s}, not a finite number"),
        ));
    }
    Ok(x)
}

/// A `timestamp_s` cell: finite and within ±[`MAX_TIMESTAMP_S`](crate::recording::MAX_TIMESTAMP_S).
fn parse_time(path: &Path, line: usize, s: &str) -> Result<f64> {
    let t = parse_f64(path, line, "timestamp_s", s)?;
    if t.abs() > crate::recording::MAX_TIMESTAMP_S {
        return Err(Error::line(
            path,
            line,
            format!(
                "field `timestamp_s` is {}: timestamps are within ±{:e} s",
                crate::error::shown(s),
                crate::recording::MAX_TIMESTAMP_S
            ),
        ));
    }
    Ok(t)
}

fn parse_sequence(path: &Path, line: usize, s: &str) -> Result<u8> {
    match s {
        "1" => Ok(1),
        "2" => Ok(2),
        _ => Err(Error::line(
            path,
            line,
            format!("field `sequence` is {s:?}; it must be 1 or 2"),
        )),
    }
}

/// Parses `poses.csv` text: samples per sequence, sorted and strictly increasing in
/// time, and the warnings for quaternion norms slightly off.
pub fn parse_poses(poses_path: &Path, text: &str) -> Result<([Vec<PoseSample>; 2], Vec<String>)> {
    let mut warnings = Vec::new();
    let mut poses: [Vec<PoseSample>; 2] = [Vec::new(), Vec::new()];
    for (line, c) in csv_rows(poses_path, text, POSES_HEADER)? {
        let seq = parse_sequence(poses_path, line, c[0])?;
        let t = crate::recording::whole_ns(parse_time(poses_path, line, c[1])?);
        let names = ["qw", "qx", "qy", "qz", "tx", "ty", "tz"];
        let mut v = [0.0; 7];
        for k in 0..7 {
            v[k] = parse_f64(poses_path, line, names[k], c[k + 2])?;
        }
        let q = [v[0], v[1], v[2], v[3]];
        crate::geometry::check_translation([v[4], v[5], v[6]])
            .map_err(|m| Error::line(poses_path, line, m))?;
        match check_quaternion(q) {
            QuatCheck::Reject(n) => {
                return Err(Error::line(
                    poses_path,
                    line,
                    format!("quaternion norm {n:.4} is more than 0.05 from 1"),
                ));
            }
            QuatCheck::Warn(n) => warnings.push(format!(
                "{} line {line}: quaternion norm {n:.5} is more than 1e-3 from 1 (normalised)",
                poses_path.display()
            )),
            QuatCheck::Ok => {}
        }
        let list = &mut poses[seq as usize - 1];
        if let Some(prev) = list.last() {
            if t <= prev.timestamp_s {
                return Err(Error::line(
                    poses_path,
                    line,
                    format!("timestamp {} s is not after the previous sample of sequence {seq} ({} s, line {})", shown_number(t), shown_number(prev.timestamp_s), prev.line),
                ));
            }
        }
        list.push(PoseSample {
            timestamp_s: t,
            pose: Pose::from_ndi(q, [v[4], v[5], v[6]]),
            ndi_quaternion: q,
            line,
        });
    }

    Ok((poses, warnings))
}

/// A field as an error message quotes it: at most 80 characters.
/// Parses `frames.csv` text: rows sorted by (sequence, frame), timestamps increasing
/// within a sequence, every file present under `root`.
pub fn parse_frames(root: &Path, frames_path: &Path, text: &str) -> Result<Vec<FrameEntry>> {
    let mut frames = Vec::new();
    let mut seen = HashSet::new();
    // Frame files lie inside the dataset folder (docs/formats.md: relative to it): an absolute
    // path, a `..` or a symlink out of the folder is refused, so a dataset cannot make
    // sonocal open what lies elsewhere.
    let real_root = std::fs::canonicalize(root).map_err(|e| Error::io(root, e))?;
    for (line, c) in csv_rows(frames_path, text, FRAMES_HEADER)? {
        let sequence = parse_sequence(frames_path, line, c[0])?;
        let frame: u32 = parse_num(frames_path, line, "frame", c[1])?;
        if frame > MAX_FRAME_INDEX {
            return Err(Error::line(
                frames_path,
                line,
                format!("field `frame` is {frame}, more than {MAX_FRAME_INDEX}"),
            ));
        }
        let timestamp_s = crate::recording::whole_ns(parse_time(frames_path, line, c[2])?);
        if c[3].is_empty() {
            return Err(Error::line(frames_path, line, "field `file` is empty"));
        }
        let rel = Path::new(c[3]);
        if !rel.components().all(|k| {
            matches!(
                k,
                std::path::Component::Normal(_) | std::path::Component::CurDir
            )
        }) {
            return Err(Error::line(
                frames_path,
                line,
                format!(
                    "field `file` is {}: it must be a path inside the dataset folder, relative to it (no leading /, no ..)",
                    crate::error::shown(c[3])
                ),
            ));
        }
        let file = root.join(rel);
        match std::fs::metadata(&file) {
            Ok(m) if m.is_file() => {}
            Ok(_) => {
                return Err(Error::line(
                    frames_path,
                    line,
                    format!(
                        "frame file {} is not a regular file (a folder, a device or a pipe)",
                        file.display()
                    ),
                ))
            }
            Err(_) => {
                return Err(Error::line(
                    frames_path,
                    line,
                    format!("frame file {} does not exist", file.display()),
                ))
            }
        }
        if !std::fs::canonicalize(&file).is_ok_and(|f| f.starts_with(&real_root)) {
            return Err(Error::line(
                frames_path,
                line,
                format!(
                    "frame file {} leads out of the dataset folder (a symbolic link): refused",
                    file.display()
                ),
            ));
        }
        if !seen.insert((sequence, frame)) {
            return Err(Error::line(
                frames_path,
                line,
                format!("sequence {sequence} frame {frame} is listed twice"),
            ));
        }
        frames.push(FrameEntry {
            sequence,
            frame,
            timestamp_s,
            source: FrameSource::File(file),
            line,
        });
    }
    if frames.is_empty() {
        return Err(Error::file(frames_path, "lists no frames"));
    }
    frames.sort_by_key(|f| (f.sequence, f.frame));
    for w in frames.windows(2) {
        if w[0].sequence == w[1].sequence && w[1].timestamp_s <= w[0].timestamp_s {
            return Err(Error::line(
                frames_path,
                w[1].line,
                format!(
                    "timestamps out of order: sequence {} frame {} at {} s is not after frame {} at {} s (line {})",
                    w[1].sequence, w[1].frame, shown_number(w[1].timestamp_s), w[0].frame, shown_number(w[0].timestamp_s), w[0].line
                ),
            ));
        }
    }

    Ok(frames)
}

/// Reads a dataset folder. Pixels are not read here (see [`load_frame`]).
pub fn read_dataset(root: &Path) -> Result<Dataset> {
    if !root.is_dir() {
        return Err(Error::file(
            root,
            "not a dataset folder (no such directory)",
        ));
    }
    let meta_path = root.join("dataset.json");
    let meta = parse_meta(
        &meta_path,
        &read_text(&meta_path, limits::DATASET_JSON, "a dataset.json")?,
    )?;
    let poses_path = root.join("poses.csv");
    let (poses, warnings) = parse_poses(
        &poses_path,
        &read_text(&poses_path, limits::POSES_CSV, "a poses.csv")?,
    )?;
    let frames_path = root.join("frames.csv");
    let frames = parse_frames(
        root,
        &frames_path,
        &read_text(&frames_path, limits::FRAMES_CSV, "a frames.csv")?,
    )?;

    let truth_path = root.join("truth.json");
    let truth = if truth_path.exists() {
        let t: Truth =
            serde_json::from_str(&read_text(&truth_path, limits::TRUTH_JSON, "a truth.json")?)
                .map_err(|e| Error::line(&truth_path, e.line().max(1), e.to_string()))?;
        t.check(&meta, &frames)
            .map_err(|m| Error::file(&truth_path, m))?;
        Some(t)
    } else {
        None
    };

    let ds = Dataset {
        root: Some(root.to_path_buf()),
        meta,
        frames,
        poses,
        truth,
        warnings,
    };
    for f in &ds.frames {
        ds.pose_at(f.sequence, f.timestamp_s).map_err(|msg| {
            Error::line(
                &frames_path,
                f.line,
                format!("sequence {} frame {}: {msg}", f.sequence, f.frame),
            )
        })?;
    }
    Ok(ds)
}

/// Pixels of one frame, checked against the dataset's image size.
pub fn load_frame(ds: &Dataset, f: &FrameEntry) -> Result<std::sync::Arc<GrayImage>> {
    let img = match &f.source {
        FrameSource::Memory(img) => img.clone(),
        FrameSource::File(path) => std::sync::Arc::new(
            crate::io::png::read_gray8_sized(
                path,
                Some((ds.meta.image.width as usize, ds.meta.image.height as usize)),
            )
            .map_err(|e| match e {
                Error::File { path, msg } => Error::Frame {
                    path,
                    sequence: f.sequence,
                    frame: f.frame,
                    msg,
                },
                other => other,
            })?,
        ),
    };
    let (w, h) = (ds.meta.image.width as usize, ds.meta.image.height as usize);
    if img.width != w || img.height != h {
        let path = match &f.source {
            FrameSource::File(p) => p.clone(),
            FrameSource::Memory(_) => PathBuf::from("<memory>"),
        };
        return Err(Error::Frame {
            path,
            sequence: f.sequence,
            frame: f.frame,
            msg: format!(
                "image is {}×{}, dataset.json says {w}×{h}",
                img.width, img.height
            ),
        });
    }
    Ok(img)
}
