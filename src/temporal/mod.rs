//! Temporal calibration (`sonocal temporal`, docs/temporal.md): how late the frames'
//! timestamps are against the tracker's, from a recording of a flat reflector (a water
//! tank's bottom) with the probe moved up and down, as PLUS measures it
//! (`vtkPlusTemporalCalibrationAlgo`; the method is PLUS's, the code is this crate's).
//!
//! - [`read_video`]: the reflector's line in each frame ([`line`]);
//! - [`read_tracker`]: the probe's tracked position, from one transform or two composed
//!   (`ProbeToReference` from `ProbeToTracker` and `ReferenceToTracker`);
//! - [`align`]: the probe's motion along its principal axis against the line's, the lag
//!   searched over ±[`Options::max_lag_s`], refined, with an interval over motion periods.
//!
//! Uses [`crate::io`] (sequence files), [`crate::calibrate::stats`] and [`crate::image`].

pub mod align;
pub mod line;
mod signal;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::Matrix4;

use crate::error::{Error, Result};
use crate::image::GrayView;
use crate::io::mha::{read_header, FrameInfo, SequenceHeader, SequenceReader};

pub use align::{align, Alignment, Options, PeriodLag, Valley};
pub use line::{Clip, Line};

/// One frame of the video: its timestamp and the lines found in it (strongest first).
#[derive(Debug, Clone, PartialEq)]
pub struct FrameLines {
    /// The frame's index in its file.
    pub index: usize,
    pub timestamp_s: f64,
    pub lines: Vec<Line>,
}

/// The video's frames with their lines.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoLines {
    pub path: PathBuf,
    pub clip: Clip,
    pub frames: Vec<FrameLines>,
    /// Frames in the file, and those marked INVALID (left out).
    pub frames_total: usize,
    pub frames_invalid: usize,
}

/// The probe's tracked positions (mm, in the transform's "to" frame), by time.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackerTrack {
    pub path: PathBuf,
    /// The transform read (`ProbeToReference`, …) and how it was made.
    pub transform: String,
    pub made_from: String,
    pub timestamps_s: Vec<f64>,
    pub positions_mm: Vec<[f64; 3]>,
    /// Samples in the file, and those whose transform is INVALID (left out).
    pub samples_total: usize,
    pub samples_invalid: usize,
}

impl TrackerTrack {
    /// The same track with every timestamp moved by `dt_s` (a clock moved).
    pub fn shifted(&self, dt_s: f64) -> Self {
        let mut t = self.clone();
        for s in &mut t.timestamps_s {
            *s += dt_s;
        }
        t
    }
}

fn frame_err(path: &Path, index: usize, msg: impl std::fmt::Display) -> Error {
    Error::file(path, format!("frame {index}: {msg}"))
}

/// A frame's timestamp: present, finite and after the previous one's.
fn timestamp(path: &Path, info: &FrameInfo, prev: Option<f64>) -> Result<f64> {
    let t = info
        .timestamp_s
        .filter(|t| t.is_finite() && t.abs() <= crate::recording::MAX_TIMESTAMP_S)
        .ok_or_else(|| frame_err(path, info.index, "no finite Timestamp"))?;
    if let Some(p) = prev.filter(|&p| t <= p) {
        return Err(frame_err(
            path,
            info.index,
            format!("Timestamp {t} s is not after the previous frame's {p} s"),
        ));
    }
    Ok(t)
}

/// The reflector's lines in every frame of a sequence file (8-bit), within `clip` (the
/// whole frame when `None`). Frames marked INVALID are left out and counted.
pub fn read_video(path: &Path, clip: Option<Clip>) -> Result<VideoLines> {
    let header = read_header(path)?;
    if header.width == 0 || header.height == 0 {
        return Err(Error::file(
            path,
            "holds no pixels (a tracker's recording?): the video is the first argument, the tracker --tracker",
        ));
    }
    let clip = match clip {
        None => Clip::whole(header.width, header.height),
        Some(c) => {
            if c.width < 2
                || c.height < 2
                || c.x + c.width > header.width
                || c.y + c.height > header.height
            {
                return Err(Error::file(
                    path,
                    format!(
                        "the clip {}×{} at ({}, {}) is not inside the {}×{} frames",
                        c.width, c.height, c.x, c.y, header.width, header.height
                    ),
                ));
            }
            c
        }
    };
    let total = header.frames;
    let mut invalid = 0;
    let mut prev = None;
    let mut reader = SequenceReader::from_header(header)?;
    let mut frames = std::iter::from_fn(|| reader.next_frame()).filter_map(|f| match f {
        Ok(f) if !f.info.image_ok => {
            invalid += 1;
            None
        }
        Ok(f) => Some(timestamp(path, &f.info, prev).map(|t| {
            prev = Some(t);
            (f.info.index, t, f.image)
        })),
        Err(e) => Some(Err(e)),
    });
    let lines = frame_lines(&mut frames, clip);
    drop(frames);
    Ok(VideoLines {
        path: path.to_path_buf(),
        clip,
        frames: lines?,
        frames_total: total,
        frames_invalid: invalid,
    })
}

/// The lines of frames given as `(index, timestamp, image)` (in time order), within
/// `clip`: each frame sampled as it comes (its pixels then dropped), the stillness taken
/// over all, then each frame's lines. The first error the frames give is returned.
pub fn frame_lines(
    frames: impl IntoIterator<Item = Result<(usize, f64, crate::image::GrayImage)>>,
    clip: Clip,
) -> Result<Vec<FrameLines>> {
    let columns = clip.columns();
    let mut kept: Vec<(usize, f64)> = Vec::new();
    let mut profiles: Vec<Vec<u8>> = Vec::new();
    for f in frames {
        let (index, t, image) = f?;
        if clip.x + clip.width > image.width || clip.y + clip.height > image.height {
            return Err(Error::Invalid(format!(
                "frame {index}: {}×{} does not hold the clip {}×{} at ({}, {})",
                image.width, image.height, clip.width, clip.height, clip.x, clip.y
            )));
        }
        profiles.push(line::profiles(GrayView::from(&image), &clip, &columns));
        kept.push((index, t));
    }
    let still = line::stillness(&profiles);
    let found: Vec<Vec<Line>> = crate::par::map(&profiles, |p| {
        let echoes = line::echoes(p, &still, &clip, &columns);
        line::lines(&echoes, &clip, columns.len(), LINE_SEED)
    });
    Ok(kept
        .into_iter()
        .zip(found)
        .map(|((index, timestamp_s), lines)| FrameLines {
            index,
            timestamp_s,
            lines,
        })
        .collect())
}

/// The seed of the line search's pairs (the same in every frame: a frame's lines depend
/// on its pixels only).
const LINE_SEED: u64 = 0x7E3A;

/// `AToB` split into its frames, every way it can be (`StylusTipToStylus`: `StylusTip`,
/// `Stylus`): at each `To` followed by a capital letter.
fn splits(name: &str) -> Vec<(&str, &str)> {
    let b = name.as_bytes();
    (1..b.len().saturating_sub(2))
        .filter(|&i| &b[i..i + 2] == b"To" && b[i + 2].is_ascii_uppercase())
        .map(|i| (&name[..i], &name[i + 2..]))
        .collect()
}

/// How a frame's `name` transform is made from what the frames carry.
#[derive(Debug, Clone, PartialEq)]
enum Recipe {
    Direct(String),
    Inverse(String),
    /// `inverse(second) · first`: `AToX` then `XToB` as the inverse of `BToX`.
    Through(String, String),
}

impl Recipe {
    fn describe(&self) -> String {
        match self {
            Recipe::Direct(a) => format!("{a}Transform"),
            Recipe::Inverse(a) => format!("the inverse of {a}Transform"),
            Recipe::Through(a, b) => format!("{b}Transform⁻¹ · {a}Transform"),
        }
    }

    /// The transform in one frame: `None` when a part is missing or INVALID.
    fn apply(&self, info: &FrameInfo) -> Option<Matrix4<f64>> {
        let get = |n: &str| info.transform(n).filter(|t| t.ok).map(|t| t.to_matrix());
        match self {
            Recipe::Direct(a) => get(a),
            Recipe::Inverse(a) => get(a)?.try_inverse(),
            Recipe::Through(a, b) => Some(get(b)?.try_inverse()? * get(a)?),
        }
    }
}

fn recipe(names: &BTreeMap<String, ()>, name: &str) -> Option<Recipe> {
    if names.contains_key(name) {
        return Some(Recipe::Direct(name.to_string()));
    }
    for (a, b) in splits(name) {
        let inv = format!("{b}To{a}");
        if names.contains_key(&inv) {
            return Some(Recipe::Inverse(inv));
        }
        for n in names.keys() {
            for (from, to) in splits(n) {
                let other = format!("{b}To{to}");
                if from == a && names.contains_key(&other) {
                    return Some(Recipe::Through(n.clone(), other));
                }
            }
        }
    }
    None
}

/// The default transform: `ProbeToReference` where the frames can make it, else
/// `ProbeToTracker`.
pub const DEFAULT_TRANSFORMS: [&str; 2] = ["ProbeToReference", "ProbeToTracker"];

/// The probe's positions from a sequence file's frames: `transform` (e.g.
/// `ProbeToReference`), carried as such, as its inverse, or composed through a common
/// frame (`ReferenceToTracker⁻¹ · ProbeToTracker`); by default the first of
/// [`DEFAULT_TRANSFORMS`] the frames can make. Samples whose transform is INVALID are
/// left out and counted.
pub fn read_tracker(path: &Path, transform: Option<&str>) -> Result<TrackerTrack> {
    track_of(&read_header(path)?, transform)
}

/// [`read_tracker`] on a header already read (a tracked video's own).
pub fn track_of(header: &SequenceHeader, transform: Option<&str>) -> Result<TrackerTrack> {
    let path = header.path.as_path();
    let names: BTreeMap<String, ()> = header
        .frame_info
        .iter()
        .flat_map(|f| f.transforms.keys().map(|k| (k.clone(), ())))
        .collect();
    let (name, recipe) = match transform {
        Some(n) => (n.to_string(), recipe(&names, n)),
        None => DEFAULT_TRANSFORMS
            .iter()
            .find_map(|n| recipe(&names, n).map(|r| (n.to_string(), Some(r))))
            .unwrap_or((DEFAULT_TRANSFORMS[0].to_string(), None)),
    };
    let carried: Vec<&str> = names.keys().map(|s| s.as_str()).collect();
    let Some(recipe) = recipe else {
        return Err(Error::file(
            path,
            format!(
                "no {name}Transform, and none to make it from; the frames carry {} (--probe-transform names another)",
                if carried.is_empty() {
                    "no transforms".to_string()
                } else {
                    carried
                        .iter()
                        .map(|c| format!("{c}Transform"))
                        .collect::<Vec<_>>()
                        .join(", ")
                }
            ),
        ));
    };
    let mut timestamps_s: Vec<f64> = Vec::new();
    let mut positions_mm = Vec::new();
    let mut invalid = 0;
    for info in &header.frame_info {
        let Some(m) = recipe.apply(info) else {
            invalid += 1;
            continue;
        };
        let p = [m[(0, 3)], m[(1, 3)], m[(2, 3)]];
        if p.iter().any(|v| !v.is_finite() || v.abs() > 1e6) {
            return Err(frame_err(
                path,
                info.index,
                format!("{name}: position {p:?} mm is not a tracked position"),
            ));
        }
        let t = timestamp(path, info, timestamps_s.last().copied())?;
        timestamps_s.push(t);
        positions_mm.push(p);
    }
    Ok(TrackerTrack {
        path: path.to_path_buf(),
        transform: name,
        made_from: recipe.describe(),
        timestamps_s,
        positions_mm,
        samples_total: header.frame_info.len(),
        samples_invalid: invalid,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transform_names_split_at_each_to() {
        assert_eq!(splits("ProbeToReference"), vec![("Probe", "Reference")]);
        assert_eq!(splits("StylusTipToStylus"), vec![("StylusTip", "Stylus")]);
        assert_eq!(splits("Tool"), vec![]);
        let names: BTreeMap<String, ()> = ["ProbeToTracker", "ReferenceToTracker"]
            .iter()
            .map(|s| (s.to_string(), ()))
            .collect();
        assert_eq!(
            recipe(&names, "ProbeToReference"),
            Some(Recipe::Through(
                "ProbeToTracker".into(),
                "ReferenceToTracker".into()
            ))
        );
        assert_eq!(
            recipe(&names, "TrackerToProbe"),
            Some(Recipe::Inverse("ProbeToTracker".into()))
        );
        assert_eq!(recipe(&names, "StylusToReference"), None);
    }
}
