//! A dataset whose curves are PLUS recordings, read in place (dataset.json `recordings`,
//! docs/formats.md): each curve's frames from its sequence file (pixels inflated when a
//! stage asks for them, never the file whole), its probe poses from the frames' own
//! `<probe_transform>Transform`, or — when the tracker was recorded on its own — every
//! sample of the tracker's sequence file.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::geometry::{check_quaternion, Pose, QuatCheck};
use crate::image::GrayView;
use crate::io::mha::{format_transform, read_header, FrameInfo, SequenceFrames, SequenceWriter};
use crate::io::NotInside;
use crate::recording::{whole_ns, Dataset, DatasetMeta, FrameEntry, FrameSource, PoseSample};

/// `root/rel`, refused unless it is a regular file inside `root` (the rule frames.csv's
/// files follow, [`crate::io::file_inside`]).
fn inside(root: &Path, rel: &Path, what: &str) -> Result<PathBuf> {
    let file = root.join(rel);
    let real_root = std::fs::canonicalize(root).map_err(|e| Error::io(root, e))?;
    let why = match crate::io::file_inside(root, &real_root, rel) {
        Ok(file) => return Ok(file),
        // dataset.json's reader checked the names.
        Err(NotInside::Named) => "is not named inside the dataset folder",
        Err(NotInside::NotRegular) => "is not a regular file",
        Err(NotInside::Missing) => "does not exist",
        Err(NotInside::LeadsOut) => "leads out of the dataset folder (a symbolic link): refused",
    };
    Err(Error::file(
        root.join("dataset.json"),
        format!("field `recordings`: {what} {} {why}", file.display()),
    ))
}

fn frame_err(path: &Path, info: &FrameInfo, msg: impl std::fmt::Display) -> Error {
    Error::file(path, format!("frame {}: {msg}", info.index))
}

/// A frame's timestamp on the nanosecond grid, required and increasing.
fn stamp(path: &Path, info: &FrameInfo, prev: Option<f64>) -> Result<f64> {
    let t = info
        .timestamp_s
        .ok_or_else(|| frame_err(path, info, "no Timestamp"))?;
    if !(t.is_finite() && t.abs() <= crate::recording::MAX_TIMESTAMP_S) {
        return Err(frame_err(
            path,
            info,
            format!(
                "Timestamp {} is not within ±{:e} s",
                crate::error::shown_number(t),
                crate::recording::MAX_TIMESTAMP_S
            ),
        ));
    }
    let t = whole_ns(t);
    if let Some(p) = prev {
        if t <= p {
            return Err(frame_err(
                path,
                info,
                format!("Timestamp {t} s is not after the previous frame's {p} s"),
            ));
        }
    }
    Ok(t)
}

/// The poses a file's frames carry (`<transform>Transform`), with the indices of those
/// whose transform is INVALID.
fn poses_of<'a>(
    path: &Path,
    frames: impl IntoIterator<Item = &'a FrameInfo>,
    transform: &str,
    warnings: &mut Vec<String>,
) -> Result<(Vec<PoseSample>, Vec<usize>)> {
    let mut poses: Vec<PoseSample> = Vec::new();
    let mut invalid = Vec::new();
    for info in frames {
        let Some((q, t)) = crate::io::convert::frame_pose(path, info, transform)? else {
            invalid.push(info.index);
            continue;
        };
        if let QuatCheck::Warn(norm) = check_quaternion(q) {
            warnings.push(format!(
                "{} frame {}: quaternion norm {norm:.5} is more than 1e-3 from 1 (normalised)",
                path.display(),
                info.index
            ));
        }
        let timestamp_s = stamp(path, info, poses.last().map(|p| p.timestamp_s))?;
        poses.push(PoseSample {
            timestamp_s,
            pose: Pose::from_ndi(q, t),
            ndi_quaternion: q,
            line: info.index,
        });
    }
    Ok((poses, invalid))
}

/// Reads a dataset folder whose dataset.json names `recordings` (no frames.csv, no poses.csv).
pub fn read_recordings(root: &Path, meta: DatasetMeta, warnings: Vec<String>) -> Result<Dataset> {
    let recs = meta
        .recordings
        .clone()
        .ok_or_else(|| Error::file(root.join("dataset.json"), "names no recordings"))?;
    for table in ["frames.csv", "poses.csv"] {
        if root.join(table).exists() {
            return Err(Error::file(
                root.join("dataset.json"),
                format!(
                    "field `recordings`: the folder also has {table}; a dataset is either its recordings or its tables (remove one)"
                ),
            ));
        }
    }
    let mut ds = Dataset {
        root: Some(root.to_path_buf()),
        meta,
        frames: Vec::new(),
        poses: [Vec::new(), Vec::new()],
        truth: None,
        warnings,
        frames_left_out: 0,
    };
    let (w, h) = (ds.meta.image.width as usize, ds.meta.image.height as usize);
    for (k, rec) in recs.iter().enumerate() {
        let sequence = k as u8 + 1;
        let video = inside(root, &rec.video, &format!("curve {sequence}'s recording"))?;
        // Held once, by the frames that read from it; everything below looks through it.
        let file = Arc::new(SequenceFrames::new(read_header(&video)?));
        let header = file.header();
        if (header.width, header.height) != (w, h) {
            return Err(Error::file(
                &video,
                format!(
                    "frames are {}×{}, dataset.json says {w}×{h}",
                    header.width, header.height
                ),
            ));
        }
        if let Some(s) = header
            .frame_info
            .iter()
            .find_map(|f| f.fields.get("SonocalSequence"))
        {
            return Err(Error::file(
                &video,
                format!(
                    "is a dataset sonocal wrote (its frames carry SonocalSequence {s}), not one curve's recording: calibrate it as it is"
                ),
            ));
        }
        let transform = ds.meta.probe_transform.clone();
        let mut skipped_image = Vec::new();
        let usable: Vec<&FrameInfo> = header
            .frame_info
            .iter()
            .filter(|f| {
                if !f.image_ok {
                    skipped_image.push(f.index);
                }
                f.image_ok
            })
            .collect();
        let (poses, invalid) = match &rec.tracker {
            Some(t) => {
                let tracker = inside(root, t, &format!("curve {sequence}'s tracker"))?;
                let th = read_header(&tracker)?;
                let (poses, invalid) =
                    poses_of(&tracker, &th.frame_info, &transform, &mut ds.warnings)?;
                if !invalid.is_empty() {
                    ds.warnings.push(format!(
                        "{}: {} tracker samples with an INVALID {transform}Transform skipped",
                        tracker.display(),
                        invalid.len()
                    ));
                }
                if poses.is_empty() {
                    return Err(Error::file(
                        &tracker,
                        format!("holds no valid {transform}Transform: no tracker sample for curve {sequence}"),
                    ));
                }
                (poses, Vec::new())
            }
            None => poses_of(&video, usable.iter().copied(), &transform, &mut ds.warnings)?,
        };
        let mut prev = None;
        let skip: std::collections::HashSet<usize> = invalid.iter().copied().collect();
        for info in usable.iter().filter(|f| !skip.contains(&f.index)) {
            let timestamp_s = stamp(&video, info, prev)?;
            prev = Some(timestamp_s);
            let frame = u32::try_from(info.index)
                .map_err(|_| frame_err(&video, info, "index too large"))?;
            ds.frames.push(FrameEntry {
                sequence,
                frame,
                timestamp_s,
                source: FrameSource::Sequence {
                    file: file.clone(),
                    index: info.index,
                },
                line: info.index,
            });
        }
        for (skipped, why) in [
            (skipped_image, "marked INVALID".to_string()),
            (invalid, format!("with an INVALID {transform}Transform")),
        ] {
            if !skipped.is_empty() {
                ds.warnings.push(format!(
                    "{}: {} frames {why} skipped",
                    video.display(),
                    skipped.len()
                ));
            }
        }
        ds.poses[k] = poses;
    }
    if ds.frames.is_empty() {
        return Err(Error::file(
            root.join("dataset.json"),
            "the recordings hold no usable frame",
        ));
    }
    Ok(ds)
}

/// Writes curve `sequence` of `ds` as PLUS records a curve whose tracker was recorded on its
/// own: `video` (each frame's `Timestamp`, `ImageStatus`, `FrameNumber`, no pose) and
/// `tracker` (frames without pixels, `DimSize = 0 0 N`: every tracker sample's
/// `<probe_transform>Transform` with its status and `Timestamp`). No sonocal field: what a
/// lab's PLUS would have written. The frames must be numbered from 0 without a gap (a
/// recording's frame number is its index in the file).
pub fn write_plus_curve(
    ds: &Dataset,
    sequence: u8,
    video: &Path,
    tracker: &Path,
    compressed: bool,
) -> Result<()> {
    let transform = &ds.meta.probe_transform;
    let (w, h) = (ds.meta.image.width as usize, ds.meta.image.height as usize);
    let global = vec![("UltrasoundImageOrientation".to_string(), "MF".to_string())];
    let mut out = SequenceWriter::create(video, w, h, compressed, global.clone())?;
    for (n, f) in ds
        .frames
        .iter()
        .filter(|f| f.sequence == sequence)
        .enumerate()
    {
        if f.frame as usize != n {
            return Err(Error::file(
                video,
                format!(
                    "sequence {sequence} frame {}: a PLUS recording numbers its frames by their place (this one is {n})",
                    f.frame
                ),
            ));
        }
        let img = crate::io::dataset::load_frame(ds, f)?;
        out.write_frame(
            GrayView::from(img.as_ref()),
            vec![
                ("FrameNumber".into(), n.to_string()),
                ("Timestamp".into(), format!("{}", f.timestamp_s)),
                ("ImageStatus".into(), "OK".into()),
            ],
        )?;
    }
    out.finish()?;
    let mut out = SequenceWriter::create(tracker, 0, 0, false, global)?;
    for (n, p) in ds.poses[sequence as usize - 1].iter().enumerate() {
        out.write_frame(
            GrayView::new(0, 0, &[])
                .ok_or_else(|| Error::file(tracker, "a frame without pixels"))?,
            vec![
                ("FrameNumber".into(), n.to_string()),
                (
                    format!("{transform}Transform"),
                    format_transform(&p.pose.matrix()),
                ),
                (format!("{transform}TransformStatus"), "OK".into()),
                ("Timestamp".into(), format!("{}", p.timestamp_s)),
                ("ImageStatus".into(), "INVALID".into()),
            ],
        )?;
    }
    out.finish()
}

/// The files [`write_plus_dataset`] writes: what `--force` may replace in its folder.
pub fn plus_dataset_entry(name: &str) -> bool {
    matches!(name, "dataset.json" | "truth.json") || PLUS_FILES.iter().flatten().any(|f| *f == name)
}

/// Each curve's video and tracker file in a folder [`write_plus_dataset`] writes.
pub const PLUS_FILES: [[&str; 2]; 2] = [
    ["c1_video.igs.mha", "c1_tracker.igs.mha"],
    ["c2_video.igs.mha", "c2_tracker.igs.mha"],
];

/// Writes `ds` as a lab's folder of PLUS recordings would be: each curve's video and
/// tracker files ([`write_plus_curve`], [`PLUS_FILES`]), dataset.json naming them in
/// `recordings`, and truth.json when `ds` has one — whole or not at all.
pub fn write_plus_dataset(out: &Path, force: bool, ds: &Dataset, compressed: bool) -> Result<()> {
    crate::io::write_staged(out, force, plus_dataset_entry, |staging| {
        std::fs::create_dir_all(staging).map_err(|e| Error::io(staging, e))?;
        for (k, [video, tracker]) in PLUS_FILES.iter().enumerate() {
            write_plus_curve(
                ds,
                k as u8 + 1,
                &staging.join(video),
                &staging.join(tracker),
                compressed,
            )?;
        }
        let meta = DatasetMeta {
            recordings: Some(PLUS_FILES.map(|[v, t]| crate::recording::Recording {
                video: PathBuf::from(v),
                tracker: Some(PathBuf::from(t)),
            })),
            ..ds.meta.clone()
        };
        let json = staging.join("dataset.json");
        std::fs::write(&json, crate::io::dataset::meta_json(&meta))
            .map_err(|e| Error::io(&json, e))?;
        if let Some(t) = &ds.truth {
            let text = serde_json::to_string(t).map_err(|e| Error::Invalid(e.to_string()))?;
            let file = staging.join("truth.json");
            std::fs::write(&file, text).map_err(|e| Error::io(&file, e))?;
        }
        Ok(())
    })
}

/// The files [`write_tank`] writes.
pub const TANK_FILES: [&str; 3] = ["video.igs.mha", "tracker.igs.mha", "truth.json"];

/// The files [`write_tank`] writes: what `--force` may replace in its folder.
pub fn tank_entry(name: &str) -> bool {
    TANK_FILES.contains(&name)
}

/// Writes a simulated water-tank recording as PLUS records one (`sonocal temporal`'s
/// input): the video's frames with their timestamps, the tracker's samples
/// (`ProbeToTrackerTransform`, `ReferenceToTrackerTransform`) in a file of their own,
/// and truth.json with the lag in both conventions — whole or not at all.
pub fn write_tank(out: &Path, force: bool, rec: &crate::sim::tank::TankRecording) -> Result<()> {
    crate::io::write_staged(out, force, tank_entry, |staging| {
        std::fs::create_dir_all(staging).map_err(|e| Error::io(staging, e))?;
        let (w, h) = (rec.config.width, rec.config.height);
        let spacing = rec.config.mm_per_px;
        let global = vec![("UltrasoundImageOrientation".to_string(), "MF".to_string())];
        let video = staging.join(TANK_FILES[0]);
        let mut out = SequenceWriter::create(&video, w, h, true, global.clone())?;
        for (n, (t, img)) in rec.frames.iter().enumerate() {
            out.write_frame(
                GrayView::from(img),
                vec![
                    ("FrameNumber".into(), n.to_string()),
                    ("Timestamp".into(), format!("{t}")),
                    ("ImageStatus".into(), "OK".into()),
                ],
            )?;
        }
        out.finish()?;
        let tracker = staging.join(TANK_FILES[1]);
        let mut out = SequenceWriter::create(&tracker, 0, 0, false, global)?;
        let empty = GrayView::new(0, 0, &[])
            .ok_or_else(|| Error::file(&tracker, "a frame without pixels"))?;
        for (n, (t, probe, reference)) in rec.tracker.iter().enumerate() {
            out.write_frame(
                empty,
                vec![
                    ("FrameNumber".into(), n.to_string()),
                    ("ProbeToTrackerTransform".into(), format_transform(probe)),
                    ("ProbeToTrackerTransformStatus".into(), "OK".into()),
                    (
                        "ReferenceToTrackerTransform".into(),
                        format_transform(reference),
                    ),
                    ("ReferenceToTrackerTransformStatus".into(), "OK".into()),
                    ("Timestamp".into(), format!("{t}")),
                    ("ImageStatus".into(), "INVALID".into()),
                ],
            )?;
        }
        out.finish()?;
        let truth = serde_json::json!({
            "format": "sonocal-tank-truth/1",
            "lag_s": rec.config.lag_s,
            "plus_tracker_lag_s": -rec.config.lag_s,
            "mm_per_px": spacing,
            "seed": rec.config.seed,
        });
        let file = staging.join(TANK_FILES[2]);
        std::fs::write(&file, truth.to_string()).map_err(|e| Error::io(&file, e))?;
        Ok(())
    })
}

/// Real B-mode tissue for the simulator (`simulate --tissue`): the frames of a sequence
/// file whose `ImageStatus` is OK (at most [`crate::sim::tissue::MAX_FRAMES`], evenly
/// spaced), cropped to their scanned area. The error names the file and the frame.
pub fn read_tissue(path: &Path) -> Result<crate::sim::tissue::TissueBackground> {
    use crate::sim::tissue::{TissueBackground, MAX_FRAMES};
    let header = read_header(path)?;
    if header.width == 0 || header.height == 0 {
        return Err(Error::file(
            path,
            "its frames have no pixels (a tracker's recording): real tissue needs a video sequence",
        ));
    }
    let step = header.frames.div_ceil(MAX_FRAMES).max(1);
    let mut reader = crate::io::mha::SequenceReader::from_header(header)?;
    let mut frames = Vec::new();
    while let Some(frame) = reader.next_frame() {
        let frame = frame?;
        if frame.info.index % step == 0 && frame.info.image_ok {
            frames.push(frame.image);
        }
    }
    TissueBackground::from_frames(path.display().to_string(), frames)
        .map_err(|why| Error::file(path, format!("no real tissue here: {why}")))
}
