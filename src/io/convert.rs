//! Between a PLUS / MetaImage sequence file and a dataset (docs/formats.md) (folder or in memory).
//!
//! A dataset written as a sequence file keeps everything it needs: frames of both
//! sequences in the dataset's order, each with its probe pose at the frame's time
//! (`ProbeToTrackerTransform`, as PLUS writes it, and `SonocalProbeToTrackerPose` —
//! the quaternion and translation the engine uses, so that reading back is exact),
//! `Timestamp`, `ImageStatus`, `SonocalSequence` and `SonocalFrame`; the geometry
//! (`dataset.json`) and any truth as one-line JSON header keys `SonocalDataset` and
//! `SonocalTruth`. A sequence file from elsewhere (PLUS) has no marker or bracket
//! geometry: reading it as a dataset takes that from a given `dataset.json`, puts every
//! frame in sequence 1, and takes the pose from `ProbeToTrackerTransform`. Frames marked
//! INVALID, or whose probe transform is, are skipped and counted in the warnings.

use std::path::Path;
use std::sync::Arc;

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

use crate::error::{Error, Result};
use crate::geometry::Pose;
use crate::image::GrayView;
use crate::io::dataset::{load_frame, meta_json, parse_meta};
use crate::io::mha::{format_transform, FrameInfo, SequenceReader, SequenceWriter};
use crate::recording::{Dataset, DatasetMeta, FrameEntry, FrameSource, PoseSample, Truth};

const KEY_DATASET: &str = "SonocalDataset";
const KEY_TRUTH: &str = "SonocalTruth";
const FIELD_POSE: &str = "SonocalProbeToTrackerPose";
const FIELD_SEQUENCE: &str = "SonocalSequence";
const FIELD_FRAME: &str = "SonocalFrame";
/// The transform a frame's probe pose comes from unless dataset.json names another.
pub const PROBE_TRANSFORM: &str = crate::recording::DEFAULT_PROBE_TRANSFORM;

/// Writes `ds` as one sequence file; returns the frames written.
pub fn write_sequence(
    ds: &Dataset,
    out: &Path,
    compressed: bool,
    progress: &dyn Fn(),
) -> Result<usize> {
    if let crate::recording::PhaseRule::Signal { file, .. } = &ds.meta.breathing {
        return Err(Error::Invalid(format!(
            "this dataset's breaths come from a breathing signal ({}), which a sequence file cannot hold: convert it to a dataset folder instead",
            file.display()
        )));
    }
    let one_line = |s: String| s.split_whitespace().collect::<Vec<_>>().join(" ");
    // Each frame's pose is written at its tracker time (a given lag already applied), so
    // the file's geometry says no lag: read back, each frame finds the pose written with it.
    // Nor does it name the recordings the frames came from: they are in the file.
    let written_meta = DatasetMeta {
        tracker_lag_s: 0.0,
        tracker_lag_known: ds.meta.tracker_lag_known.shifted(ds.meta.tracker_lag_s),
        recordings: None,
        ..ds.meta.clone()
    };
    let mut global = vec![
        ("UltrasoundImageOrientation".to_string(), "MF".to_string()),
        (
            "ElementSpacing".to_string(),
            format!(
                "{} {} 1",
                ds.meta.image.mm_per_px[0], ds.meta.image.mm_per_px[1]
            ),
        ),
        (KEY_DATASET.to_string(), one_line(meta_json(&written_meta))),
    ];
    if let Some(t) = &ds.truth {
        let json = serde_json::to_string(t)
            .map_err(|e| Error::Invalid(format!("truth cannot be written: {e}")))?;
        global.extend(split_key(KEY_TRUTH, &json));
    }
    // What the reader takes (docs/formats.md), known before any frame is written: the
    // header's lines (7 a frame) and its global part's bytes.
    let lines = global.len() + 20 + 7 * ds.frames.len();
    let bytes: usize = global.iter().map(|(k, v)| k.len() + v.len() + 4).sum();
    if lines > crate::io::mha::MAX_HEADER_LINES || bytes as u64 > crate::io::mha::MAX_HEADER_BYTES {
        return Err(Error::file(
            out,
            format!(
                "not written: {} frames and {bytes} bytes of geometry and truth make a header of more than a reader takes ({} lines, {} MiB)",
                ds.frames.len(),
                crate::io::mha::MAX_HEADER_LINES,
                crate::io::mha::MAX_HEADER_BYTES >> 20
            ),
        ));
    }
    let g = &ds.meta.image;
    crate::io::sweep_stale(out);
    let mut w =
        SequenceWriter::create(out, g.width as usize, g.height as usize, compressed, global)?;
    for f in &ds.frames {
        if crate::interrupt::interrupted() {
            // The writer's temporary pixel file goes with it (Drop); nothing is replaced.
            return Err(Error::file(out, "interrupted: not written"));
        }
        let img = load_frame(ds, f)?;
        let pose = ds.frame_pose(f).map_err(|msg| Error::Frame {
            path: ds.root.clone().unwrap_or_default(),
            sequence: f.sequence,
            frame: f.frame,
            msg,
        })?;
        let q = pose.rotation.quaternion();
        let t = pose.translation;
        w.write_frame(
            GrayView::from(img.as_ref()),
            vec![
                (
                    format!("{}Transform", ds.meta.probe_transform),
                    format_transform(&pose.matrix()),
                ),
                (
                    format!("{}TransformStatus", ds.meta.probe_transform),
                    "OK".into(),
                ),
                (
                    FIELD_POSE.into(),
                    format!("{} {} {} {} {} {} {}", q.w, q.i, q.j, q.k, t.x, t.y, t.z),
                ),
                ("Timestamp".into(), format!("{}", f.timestamp_s)),
                ("ImageStatus".into(), "OK".into()),
                (FIELD_SEQUENCE.into(), f.sequence.to_string()),
                (FIELD_FRAME.into(), f.frame.to_string()),
            ],
        )?;
        progress();
    }
    let n = ds.frames.len();
    w.finish()?;
    Ok(n)
}

/// The most bytes of a value one header line carries: a longer value (a long
/// simulation's truth) goes on several lines.
const PART_BYTES: usize = 512 << 10;

/// `key = value` as header lines: one when the value is short, else `KEYParts = N` and
/// `KEY0000 = …`, `KEY0001 = …` (cut between characters that are not white space, which
/// a header trims).
fn split_key(key: &str, value: &str) -> Vec<(String, String)> {
    if value.len() <= PART_BYTES {
        return vec![(key.to_string(), value.to_string())];
    }
    let mut parts = Vec::new();
    let mut rest = value;
    while !rest.is_empty() {
        let mut at = rest.len().min(PART_BYTES);
        while at < rest.len()
            && (!rest.is_char_boundary(at)
                || rest[..at].ends_with(char::is_whitespace)
                || rest[at..].starts_with(char::is_whitespace))
        {
            at += 1;
        }
        parts.push(rest[..at].to_string());
        rest = &rest[at..];
    }
    let mut v = vec![(format!("{key}Parts"), parts.len().to_string())];
    v.extend(
        parts
            .into_iter()
            .enumerate()
            .map(|(i, p)| (format!("{key}{i:04}"), p)),
    );
    v
}

/// A value written by [`split_key`], joined again.
fn joined_key(
    path: &Path,
    h: &crate::io::mha::SequenceHeader,
    key: &str,
) -> Result<Option<String>> {
    if let Some(v) = h.get(key) {
        return Ok(Some(v.to_string()));
    }
    let Some(n) = h.get(&format!("{key}Parts")) else {
        return Ok(None);
    };
    let n: usize = n
        .trim()
        .parse()
        .map_err(|_| Error::file(path, format!("{key}Parts = {n}: not a count")))?;
    let mut v = String::new();
    for i in 0..n {
        let part = h
            .get(&format!("{key}{i:04}"))
            .ok_or_else(|| Error::file(path, format!("{key}Parts = {n} but no {key}{i:04}")))?;
        v.push_str(part);
    }
    Ok(Some(v))
}

fn frame_err(path: &Path, info: &FrameInfo, msg: impl std::fmt::Display) -> Error {
    Error::file(path, format!("frame {}: {msg}", info.index))
}

/// The probe pose of a frame: `SonocalProbeToTrackerPose` when present, else the
/// rigid `<transform>Transform` (dataset.json's `probe_transform`, `ProbeToTracker` by
/// default; refused when scaled or sheared); none when the frame's
/// `<transform>TransformStatus` is INVALID, whichever field carries the pose.
pub(crate) fn frame_pose(
    path: &Path,
    info: &FrameInfo,
    transform: &str,
) -> Result<Option<([f64; 4], [f64; 3])>> {
    let status = info.fields.get(&format!("{transform}TransformStatus"));
    if info.transform(transform).is_some_and(|t| !t.ok)
        || status.is_some_and(|v| v.trim().eq_ignore_ascii_case("INVALID"))
    {
        return Ok(None);
    }
    if let Some(v) = info.fields.get(FIELD_POSE) {
        let n: Vec<f64> = v
            .split_whitespace()
            .map(|x| x.parse::<f64>().ok().filter(|x| x.is_finite()))
            .collect::<Option<_>>()
            .ok_or_else(|| {
                frame_err(path, info, format!("{FIELD_POSE} = {v}: numbers expected"))
            })?;
        if n.len() != 7 {
            return Err(frame_err(
                path,
                info,
                format!("{FIELD_POSE}: {} numbers, 7 expected", n.len()),
            ));
        }
        let q = [n[0], n[1], n[2], n[3]];
        // The same rule as a poses.csv row: normalised, refused when far from unit.
        if let crate::geometry::QuatCheck::Reject(norm) = crate::geometry::check_quaternion(q) {
            return Err(frame_err(
                path,
                info,
                format!("{FIELD_POSE}: quaternion norm {norm:.4} is more than 0.05 from 1"),
            ));
        }
        let t = [n[4], n[5], n[6]];
        crate::geometry::check_translation(t)
            .map_err(|m| frame_err(path, info, format!("{FIELD_POSE}: {m}")))?;
        return Ok(Some((q, t)));
    }
    let Some(t) = info.transform(transform) else {
        return Err(frame_err(path, info, format!("no {transform}Transform")));
    };
    if !t.ok {
        return Ok(None);
    }
    let m = t.to_matrix();
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    if (r.transpose() * r - Matrix3::identity()).norm() > 1e-3 || r.determinant() < 0.0 {
        return Err(frame_err(
            path,
            info,
            format!("{transform}Transform is not a rigid transform (scaled, sheared or mirrored)"),
        ));
    }
    let q = UnitQuaternion::from_matrix(&r);
    let tr = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
    crate::geometry::check_translation([tr.x, tr.y, tr.z])
        .map_err(|m| frame_err(path, info, format!("{transform}Transform: {m}")))?;
    Ok(Some(([q.w, q.i, q.j, q.k], [tr.x, tr.y, tr.z])))
}

/// Reads a sequence file as an in-memory dataset (its frames held in memory, as a
/// calibration needs them). `meta`: the geometry for a file that does not carry it
/// (required then, and it overrides the file's own when given).
pub fn read_sequence_dataset(path: &Path, meta: Option<DatasetMeta>) -> Result<Dataset> {
    read_sequence_with(path, meta, &mut |_, _, img| {
        Ok(FrameSource::Memory(Arc::new(img)))
    })
}

/// Converts a sequence file into a dataset folder frame by frame (one frame in memory at
/// a time; the folder appears whole at the end or not at all). Returns the dataset read
/// (its frames pointing at files that were renamed into `out`).
pub fn sequence_to_folder(
    path: &Path,
    meta: Option<DatasetMeta>,
    out: &Path,
    force: bool,
) -> Result<Dataset> {
    let mut read = None;
    crate::io::write_staged(out, force, crate::io::dataset::dataset_entry, |staging| {
        let frames = staging.join("frames");
        std::fs::create_dir_all(&frames).map_err(|e| Error::io(&frames, e))?;
        let ds = read_sequence_with(path, meta, &mut |sequence, frame, img| {
            if crate::interrupt::interrupted() {
                return Err(Error::file(out, "interrupted: not written"));
            }
            let name = crate::io::dataset::frame_file_name(sequence, frame);
            let file = staging.join(&name);
            let bytes = crate::io::png::encode_gray8(&img).map_err(|m| Error::file(&file, m))?;
            std::fs::write(&file, bytes).map_err(|e| Error::io(&file, e))?;
            Ok(FrameSource::File(out.join(name)))
        })?;
        crate::io::dataset::write_tables(staging, &ds)?;
        read = Some(ds);
        Ok(())
    })?;
    read.ok_or_else(|| Error::file(out, "nothing converted"))
}

/// Where each frame's pixels go as the file is read (given its sequence and frame).
type FrameStore<'a> = dyn FnMut(u8, u32, crate::image::GrayImage) -> Result<FrameSource> + 'a;

fn read_sequence_with(
    path: &Path,
    meta: Option<DatasetMeta>,
    store: &mut FrameStore<'_>,
) -> Result<Dataset> {
    let mut reader = SequenceReader::open(path)?;
    let h = reader.header();
    let meta = match (meta, h.get(KEY_DATASET)) {
        (Some(m), _) => m,
        (None, Some(text)) => parse_meta(path, text)?,
        (None, None) => {
            return Err(Error::file(
                path,
                "a sequence file without sonocal's geometry (a PLUS recording) needs a dataset.json for the markers and bracket (--meta)",
            ))
        }
    };
    let truth: Option<Truth> = match joined_key(path, h, KEY_TRUTH)? {
        Some(t) => Some(
            serde_json::from_str(&t).map_err(|e| Error::file(path, format!("{KEY_TRUTH}: {e}")))?,
        ),
        None => None,
    };
    let (w, hgt) = (meta.image.width as usize, meta.image.height as usize);
    if (h.width, h.height) != (w, hgt) {
        return Err(Error::file(
            path,
            format!(
                "frames are {}×{}, the geometry says {w}×{hgt}",
                h.width, h.height
            ),
        ));
    }
    let mut ds = Dataset {
        root: None,
        meta,
        frames: Vec::new(),
        poses: [Vec::new(), Vec::new()],
        truth,
        warnings: Vec::new(),
        frames_left_out: 0,
    };
    let mut next_frame = [0u32; 2];
    let (mut skipped_image, mut skipped_pose) = (Vec::new(), Vec::new());
    while let Some(f) = reader.next_frame() {
        let f = f?;
        let info = &f.info;
        if !info.image_ok {
            skipped_image.push(info.index);
            continue;
        }
        let Some((q, t)) = frame_pose(path, info, &ds.meta.probe_transform)? else {
            skipped_pose.push(info.index);
            continue;
        };
        if let crate::geometry::QuatCheck::Warn(norm) = crate::geometry::check_quaternion(q) {
            ds.warnings.push(format!(
                "{} frame {}: quaternion norm {norm:.5} is more than 1e-3 from 1 (normalised)",
                path.display(),
                info.index
            ));
        }
        let sequence: u8 = match info.fields.get(FIELD_SEQUENCE) {
            Some(s) => match s.as_str() {
                "1" => 1,
                "2" => 2,
                _ => {
                    return Err(frame_err(
                        path,
                        info,
                        format!("{FIELD_SEQUENCE} = {s}: 1 or 2 expected"),
                    ))
                }
            },
            None => {
                return Err(Error::file(
                    path,
                    "a PLUS recording holds one curve, and nothing here says which: put it beside a dataset.json that names both curves' recordings (\"recordings\": {\"1\": \"c1.igs.mha\", \"2\": \"c2.igs.mha\"}, docs/formats.md) and give that folder",
                ))
            }
        };
        let s = sequence as usize - 1;
        let frame = match info.fields.get(FIELD_FRAME) {
            Some(v) => v.parse::<u32>().map_err(|_| {
                frame_err(
                    path,
                    info,
                    format!("{FIELD_FRAME} = {v}: a whole number expected"),
                )
            })?,
            None => next_frame[s],
        };
        if frame < next_frame[s] {
            return Err(frame_err(
                path,
                info,
                format!(
                    "{FIELD_FRAME} = {frame} in sequence {sequence} does not follow frame {}",
                    next_frame[s] - 1
                ),
            ));
        }
        next_frame[s] = frame + 1;
        let timestamp_s = info
            .timestamp_s
            .ok_or_else(|| frame_err(path, info, "no Timestamp"))?;
        let timestamp_s = crate::recording::whole_ns(timestamp_s);
        if let Some(prev) = ds.poses[s].last() {
            if timestamp_s <= prev.timestamp_s {
                return Err(frame_err(
                    path,
                    info,
                    format!(
                        "Timestamp {timestamp_s} s is not after the previous frame's {} s",
                        prev.timestamp_s
                    ),
                ));
            }
        }
        ds.poses[s].push(PoseSample {
            timestamp_s,
            pose: Pose::from_ndi(q, t),
            ndi_quaternion: q,
            line: info.index,
        });
        let line = info.index;
        ds.frames.push(FrameEntry {
            sequence,
            frame,
            timestamp_s,
            source: store(sequence, frame, f.image)?,
            line,
        });
    }
    for (skipped, why) in [
        (skipped_image, "marked INVALID".to_string()),
        (
            skipped_pose,
            format!("with an INVALID {}Transform", ds.meta.probe_transform),
        ),
    ] {
        if !skipped.is_empty() {
            ds.warnings.push(format!(
                "{}: {} frames {why} skipped: {skipped:?}",
                path.display(),
                skipped.len()
            ));
        }
    }
    ds.frames.sort_by_key(|f| (f.sequence, f.frame));
    if ds.frames.is_empty() {
        return Err(Error::file(path, "no usable frame"));
    }
    if let Some(t) = &ds.truth {
        t.check(&ds.meta, &ds.frames)
            .map_err(|m| Error::file(path, format!("{KEY_TRUTH}: {m}")))?;
    }
    crate::io::dataset::leave_out_frames_without_pose(&mut ds, path)?;
    Ok(ds)
}

/// Reads either kind of input: a sequence file (see [`read_sequence_dataset`]) or a
/// dataset folder (`meta` must then be `None`).
pub fn read_any(path: &Path, meta: Option<DatasetMeta>) -> Result<Dataset> {
    if crate::io::mha::is_sequence_file(path) {
        read_sequence_dataset(path, meta)
    } else {
        if meta.is_some() {
            return Err(Error::file(
                path,
                "a dataset folder has its own dataset.json: --meta is for sequence files",
            ));
        }
        crate::io::dataset::read_dataset(path)
    }
}
