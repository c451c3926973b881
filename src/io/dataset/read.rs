//! Reading and writing the dataset folder (docs/formats.md).
//!
//! Reading checks everything that is cheap to check up front (every key, every CSV
//! row, that every listed frame exists and has a tracker pose within reach, timestamp
//! order); pixels are read later, one frame at a time, by [`load_frame`], which checks
//! the PNG's format and size.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use crate::error::{shown_number, Error, Result};
use crate::geometry::{check_quaternion, Pose, QuatCheck};
use crate::image::GrayImage;
use crate::io::{limits, read_text, NotInside};
use crate::recording::{Dataset, FrameEntry, FrameSource, PoseSample, Truth};

/// Bounds that keep a hostile file from asking for absurd allocations.
pub const MAX_FRAME_INDEX: u32 = 100_000_000;
pub const FRAMES_HEADER: &str = "sequence,frame,timestamp_s,file";
pub const POSES_HEADER: &str = "sequence,timestamp_s,qw,qx,qy,qz,tx,ty,tz";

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
        let file = root.join(c[3]);
        let why = match crate::io::file_inside(root, &real_root, Path::new(c[3])) {
            Ok(_) => None,
            Err(NotInside::Named) => Some(format!(
                "field `file` is {}: it must be a path inside the dataset folder, relative to it (no leading /, no ..)",
                crate::error::shown(c[3])
            )),
            Err(NotInside::NotRegular) => Some(format!(
                "frame file {} is not a regular file (a folder, a device or a pipe)",
                file.display()
            )),
            Err(NotInside::Missing) => Some(format!("frame file {} does not exist", file.display())),
            Err(NotInside::LeadsOut) => Some(format!(
                "frame file {} leads out of the dataset folder (a symbolic link): refused",
                file.display()
            )),
        };
        if let Some(why) = why {
            return Err(Error::line(frames_path, line, why));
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
    let (meta, mut warnings) = super::parse_meta_warned(
        &meta_path,
        &read_text(&meta_path, limits::DATASET_JSON, "a dataset.json")?,
    )?;
    let frames_path = root.join("frames.csv");
    let mut ds = if meta.recordings.is_some() {
        crate::io::recordings::read_recordings(root, meta, warnings)?
    } else {
        let poses_path = root.join("poses.csv");
        let (poses, pose_warnings) = parse_poses(
            &poses_path,
            &read_text(&poses_path, limits::POSES_CSV, "a poses.csv")?,
        )?;
        let frames = parse_frames(
            root,
            &frames_path,
            &read_text(&frames_path, limits::FRAMES_CSV, "a frames.csv")?,
        )?;
        warnings.extend(pose_warnings);
        Dataset {
            root: Some(root.to_path_buf()),
            meta,
            frames,
            poses,
            truth: None,
            warnings,
            frames_left_out: 0,
        }
    };
    let truth_path = root.join("truth.json");
    if truth_path.exists() {
        let t: Truth =
            serde_json::from_str(&read_text(&truth_path, limits::TRUTH_JSON, "a truth.json")?)
                .map_err(|e| Error::line(&truth_path, e.line().max(1), e.to_string()))?;
        t.check(&ds.meta, &ds.frames)
            .map_err(|m| Error::file(&truth_path, m))?;
        ds.truth = Some(t);
    }
    let listing = if ds.meta.recordings.is_some() {
        meta_path
    } else {
        frames_path
    };
    leave_out_frames_without_pose(&mut ds, &listing)?;
    Ok(ds)
}

/// Leaves out (with a warning naming them) the frames whose tracker time
/// (`t − tracker_lag_s`) has no tracker pose within reach: a recording whose tracker
/// started late or stopped early is still calibrated from the frames it covers. A
/// sequence left with no frame is an error naming its first frame's reason.
pub fn leave_out_frames_without_pose(ds: &mut Dataset, file: &Path) -> Result<()> {
    let mut lost: Vec<(usize, String)> = Vec::new();
    for (i, f) in ds.frames.iter().enumerate() {
        if let Err(msg) = ds.frame_pose(f) {
            lost.push((i, msg));
        }
    }
    if lost.is_empty() {
        return Ok(());
    }
    for seq in [1u8, 2] {
        let total = ds.frames.iter().filter(|f| f.sequence == seq).count();
        let gone: Vec<&(usize, String)> = lost
            .iter()
            .filter(|(i, _)| ds.frames[*i].sequence == seq)
            .collect();
        if total > 0 && gone.len() == total {
            let (i, msg) = gone[0];
            let f = &ds.frames[*i];
            return Err(Error::Frame {
                path: file.to_path_buf(),
                sequence: seq,
                frame: f.frame,
                msg: format!(
                    "none of sequence {seq}'s {total} frames has a tracker pose (this one: {msg}){}",
                    if ds.meta.tracker_lag_s != 0.0 {
                        format!(
                            "; the frames are looked up at t − tracker_lag_s ({} s)",
                            shown_number(ds.meta.tracker_lag_s)
                        )
                    } else {
                        String::new()
                    }
                ),
            });
        }
    }
    let names: Vec<String> = lost
        .iter()
        .take(8)
        .map(|(i, _)| {
            let f = &ds.frames[*i];
            format!("s{} f{}", f.sequence, f.frame)
        })
        .collect();
    ds.warnings.push(format!(
        "{} frames have no tracker pose at their time and are left out: {}{} (first: {})",
        lost.len(),
        names.join(", "),
        if lost.len() > 8 { ", …" } else { "" },
        lost[0].1
    ));
    ds.frames_left_out += lost.len();
    let drop: HashSet<usize> = lost.iter().map(|(i, _)| *i).collect();
    let mut k = 0;
    ds.frames.retain(|_| {
        k += 1;
        !drop.contains(&(k - 1))
    });
    Ok(())
}

/// Pixels of one frame, checked against the dataset's image size.
pub fn load_frame(ds: &Dataset, f: &FrameEntry) -> Result<std::sync::Arc<GrayImage>> {
    // A file's error names the frame it is.
    let of_frame = |e: Error| match e {
        Error::File { path, msg } => Error::Frame {
            path,
            sequence: f.sequence,
            frame: f.frame,
            msg,
        },
        other => other,
    };
    let img = match &f.source {
        FrameSource::Memory(img) => img.clone(),
        FrameSource::Sequence { file, index } => {
            std::sync::Arc::new(file.frame(*index).map_err(of_frame)?)
        }
        FrameSource::File(path) => std::sync::Arc::new(
            crate::io::png::read_gray8_sized(
                path,
                Some((ds.meta.image.width as usize, ds.meta.image.height as usize)),
            )
            .map_err(of_frame)?,
        ),
    };
    let (w, h) = (ds.meta.image.width as usize, ds.meta.image.height as usize);
    if img.width != w || img.height != h {
        let path = match &f.source {
            FrameSource::File(p) => p.clone(),
            FrameSource::Memory(_) => PathBuf::from("<memory>"),
            FrameSource::Sequence { file, .. } => file.path().to_path_buf(),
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
