//! `dataset.json`: the rig's geometry and acquisition (docs/formats.md), parsed and checked
//! key by key, and written back.
//!
//! The image → probe map is either the paper's eq. 6 (`image.mm_per_px`, `origin_px`,
//! `probe_thickness_mm`) or a probe calibration's `image_to_probe` matrix; the bracket either
//! eq. 4's `bracket_origin_in_tracker_mm` or a rigid `tracker_to_bracket` matrix. Keys sonocal
//! does not know are warned about, naming the closest known one.

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{shown_number, Error, Result};
use crate::geometry::{check_rigid, Bracket, ImageGeometry, ImageMap, MAX_COORDINATE_MM};
use crate::recording::{
    DatasetMeta, LagKnown, PhaseRule, DEFAULT_BALL_RADIUS_MM, DEFAULT_MAX_POSE_GAP_S,
    DEFAULT_PROBE_TRANSFORM, MAX_BALL_RADIUS_MM,
};

pub const FORMAT: &str = "sonocal-dataset/1";
/// Bounds that keep a hostile file from asking for absurd allocations.
pub const MAX_FRAMES_PER_CYCLE: u32 = 100_000;
/// The most millimetres per pixel and the thickest beam (mm), the fastest frame rate (1/s)
/// and the longest pose gap (s) dataset.json may give.
pub const MAX_MM_PER_PX: f64 = 10.0;
pub const MAX_PROBE_THICKNESS_MM: f64 = 100.0;
pub const MAX_FPS: f64 = 100_000.0;
pub const MAX_POSE_GAP_S: f64 = 3_600.0;
/// The largest measured lag `tracker_lag_s` may give, s (frame grabbers with EM trackers
/// have been reported near 0.2 s).
pub const MAX_TRACKER_LAG_S: f64 = 1.0;

#[derive(Debug, Serialize, Deserialize)]
struct MetaFile {
    format: String,
    image: ImageFile,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    image_to_probe: Option<Value>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    bracket_origin_in_tracker_mm: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    tracker_to_bracket: Option<Value>,
    bracket_to_breast_translation_mm: [f64; 3],
    markers_mm: MarkersFile,
    fps: f64,
    frames_per_cycle: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    max_pose_gap_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    ball_radius_mm: Option<Value>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    tracker_lag_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    tracker_lag_ci95_s: Option<[f64; 2]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    probe_transform: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    recordings: Option<Value>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    breathing: Option<Value>,
}

#[derive(Debug, Serialize, Deserialize)]
struct ImageFile {
    width: u32,
    height: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    mm_per_px: Option<[f64; 2]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    origin_px: Option<[f64; 2]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    probe_thickness_mm: Option<f64>,
}

#[derive(Debug, Serialize, Deserialize)]
struct MarkersFile {
    c1: Vec<[f64; 3]>,
    c2: Vec<[f64; 3]>,
}

/// Parses and checks `dataset.json`; unknown keys are ignored (see [`parse_meta_warned`]).
pub fn parse_meta(path: &Path, text: &str) -> Result<DatasetMeta> {
    parse_meta_warned(path, text).map(|(m, _)| m)
}

/// Parses and checks `dataset.json`, with a warning for every key sonocal does not know
/// (naming the closest known one: a misspelled optional key is otherwise silently its
/// default). A matrix given as a file name is read from beside `path`.
pub fn parse_meta_warned(path: &Path, text: &str) -> Result<(DatasetMeta, Vec<String>)> {
    let m = deserialize(path, text)?;
    let warnings = serde_json::from_str::<Value>(text)
        .map(|v| unknown_keys(&v))
        .unwrap_or_default();
    let bad = |field: &str, why: &str| bad_field(path, field, why);
    let finite = |field: &str, xs: &[f64]| check_finite(path, field, xs);
    if m.format != FORMAT {
        return Err(bad(
            "format",
            &format!("is {:?}, expected {FORMAT:?}", m.format),
        ));
    }
    let image = image_of(path, &m)?;
    let bracket = bracket_of(path, &m)?;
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
    let lag = m.tracker_lag_s.unwrap_or(0.0);
    if !(lag.is_finite() && lag.abs() <= MAX_TRACKER_LAG_S) {
        return Err(bad(
            "tracker_lag_s",
            &format!(
                "is {}; a measured lag is within ±{MAX_TRACKER_LAG_S} s",
                shown_number(lag)
            ),
        ));
    }
    let tracker_lag_known = match (m.tracker_lag_s, m.tracker_lag_ci95_s) {
        (None, None) => LagKnown::Unknown,
        (Some(_), None) => LagKnown::Given,
        (None, Some(_)) => {
            return Err(bad(
                "tracker_lag_ci95_s",
                "is the interval of a measured lag: give the lag itself as tracker_lag_s",
            ))
        }
        (Some(_), Some([lo, hi])) => {
            if !(lo.is_finite()
                && hi.is_finite()
                && lo <= lag
                && lag <= hi
                && lo.abs() <= MAX_TRACKER_LAG_S
                && hi.abs() <= MAX_TRACKER_LAG_S)
            {
                return Err(bad(
                    "tracker_lag_ci95_s",
                    &format!(
                        "is [{}, {}]; it must be [lo, hi] (s) holding tracker_lag_s ({}), within ±{MAX_TRACKER_LAG_S} s",
                        shown_number(lo),
                        shown_number(hi),
                        shown_number(lag)
                    ),
                ));
            }
            LagKnown::Within([lo, hi])
        }
    };
    let recordings = match &m.recordings {
        None => None,
        Some(v) => Some(recordings(v).map_err(|why| bad("recordings", &why))?),
    };
    let probe_transform = match &m.probe_transform {
        None => DEFAULT_PROBE_TRANSFORM.to_string(),
        Some(name) => transform_name(name).map_err(|why| bad("probe_transform", &why))?,
    };
    let breathing = match &m.breathing {
        None => PhaseRule::Index,
        Some(v) => values::breathing(path, v)?,
    };
    check_balls(path, radius, &image, &m.markers_mm)?;
    let warnings = warnings
        .into_iter()
        .map(|w| format!("{}: {w}", path.display()))
        .collect();
    Ok((
        DatasetMeta {
            image,
            bracket,
            bracket_to_breast_translation_mm: m.bracket_to_breast_translation_mm,
            markers_mm: [m.markers_mm.c1, m.markers_mm.c2],
            fps: m.fps,
            frames_per_cycle: m.frames_per_cycle,
            max_pose_gap_s: gap,
            ball_radius_mm: radius,
            tracker_lag_s: lag,
            tracker_lag_known,
            probe_transform,
            recordings,
            breathing,
        },
        warnings,
    ))
}

/// `dataset.json` as its keys, a wrong value named by its path (`image.width`,
/// `markers_mm.c1[2]`), whatever the file's layout: serde_json's line alone names nothing in
/// a one-line file.
fn deserialize(path: &Path, text: &str) -> Result<MetaFile> {
    let de = &mut serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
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
    })
}

/// An error naming the field that is wrong.
fn bad_field(path: &Path, field: &str, why: &str) -> Error {
    Error::file(path, format!("field `{field}`: {why}"))
}

/// Finite, and within what a rig can be (coordinates within ±MAX_COORDINATE_MM): a finite
/// but absurd geometry (1e308 mm) would calibrate into NaN.
fn check_finite(path: &Path, field: &str, xs: &[f64]) -> Result<()> {
    if !xs.iter().all(|x| x.is_finite()) {
        Err(bad_field(path, field, "must be finite numbers"))
    } else if xs.iter().any(|x| x.abs() > MAX_COORDINATE_MM) {
        Err(bad_field(
            path,
            field,
            &format!("must be within ±{MAX_COORDINATE_MM} (mm or px)"),
        ))
    } else {
        Ok(())
    }
}

/// The image's size and its map into the probe body: eq. 6's three keys, or a probe
/// calibration's `image_to_probe` (never both).
fn image_of(path: &Path, m: &MetaFile) -> Result<ImageGeometry> {
    let bad = |field: &str, why: &str| bad_field(path, field, why);
    let finite = |field: &str, xs: &[f64]| check_finite(path, field, xs);
    let (width, height) = (m.image.width, m.image.height);
    if width == 0 || height == 0 || width > 16384 || height > 16384 {
        return Err(bad("image.width/height", "must be between 1 and 16384"));
    }
    if width as usize * height as usize > crate::io::png::MAX_PIXELS {
        return Err(bad(
            "image.width/height",
            &format!(
                "{width}×{height} is more than the {} Mi pixels a frame may have",
                crate::io::png::MAX_PIXELS >> 20
            ),
        ));
    }
    Ok(match (&m.image_to_probe, &m.image) {
        (
            Some(_),
            ImageFile {
                mm_per_px: None,
                origin_px: None,
                probe_thickness_mm: None,
                ..
            },
        ) => {
            let v = m.image_to_probe.as_ref().unwrap_or(&Value::Null);
            let mat = matrix_value(path, "image_to_probe", v, true)?;
            let g = ImageGeometry::from_matrix(width, height, mat)
                .map_err(|why| bad("image_to_probe", &format!("is not an ImageToProbe: {why}")))?;
            if g.mm_per_px.iter().any(|&k| k > MAX_MM_PER_PX) {
                return Err(bad(
                    "image_to_probe",
                    &format!(
                        "its pixel spacing ({} × {} mm) is more than {MAX_MM_PER_PX} mm per pixel (millimetres per pixel, never α)",
                        shown_number(g.mm_per_px[0]),
                        shown_number(g.mm_per_px[1])
                    ),
                ));
            }
            g
        }
        (Some(_), _) => {
            return Err(bad(
                "image_to_probe",
                "is given with image.mm_per_px / origin_px / probe_thickness_mm: a probe calibration's matrix replaces eq. 6's three (keep one of the two)",
            ))
        }
        (None, img) => {
            let (Some(k), Some(c), Some(p)) = (img.mm_per_px, img.origin_px, img.probe_thickness_mm)
            else {
                let missing: Vec<&str> = [
                    ("image.mm_per_px", img.mm_per_px.is_none()),
                    ("image.origin_px", img.origin_px.is_none()),
                    ("image.probe_thickness_mm", img.probe_thickness_mm.is_none()),
                ]
                .iter()
                .filter(|(_, m)| *m)
                .map(|(n, _)| *n)
                .collect();
                return Err(bad(
                    missing[0],
                    &format!(
                        "is missing ({} missing): the image → probe map is eq. 6's mm_per_px, origin_px and probe_thickness_mm, or a probe calibration's image_to_probe matrix",
                        missing.join(", ")
                    ),
                ));
            };
            finite("image.mm_per_px", &k)?;
            if k.iter().any(|&k| k <= 0.0 || k > MAX_MM_PER_PX) {
                return Err(bad(
                    "image.mm_per_px",
                    &format!(
                        "must be above 0 and at most {MAX_MM_PER_PX} (millimetres per pixel, never α)"
                    ),
                ));
            }
            finite("image.origin_px", &c)?;
            finite("image.probe_thickness_mm", &[p])?;
            if p <= 0.0 || p > MAX_PROBE_THICKNESS_MM {
                return Err(bad(
                    "image.probe_thickness_mm",
                    &format!("must be above 0 and at most {MAX_PROBE_THICKNESS_MM} mm"),
                ));
            }
            ImageGeometry::paper(width, height, k, c, p)
        }
    })
}

/// The bracket: eq. 4's origin, or a rigid `tracker_to_bracket` (never both).
fn bracket_of(path: &Path, m: &MetaFile) -> Result<Bracket> {
    let bad = |field: &str, why: &str| bad_field(path, field, why);
    let finite = |field: &str, xs: &[f64]| check_finite(path, field, xs);
    Ok(match (&m.bracket_origin_in_tracker_mm, &m.tracker_to_bracket) {
        (Some(o), None) => {
            finite("bracket_origin_in_tracker_mm", o)?;
            Bracket::Origin(*o)
        }
        (None, Some(v)) => {
            let mat = matrix_value(path, "tracker_to_bracket", v, false)?;
            check_rigid(&mat).map_err(|why| bad("tracker_to_bracket", &why))?;
            Bracket::Matrix(mat)
        }
        (Some(_), Some(_)) => {
            return Err(bad(
                "tracker_to_bracket",
                "is given with bracket_origin_in_tracker_mm: the matrix replaces eq. 4's origin (keep one of the two)",
            ))
        }
        (None, None) => {
            return Err(bad(
                "bracket_origin_in_tracker_mm",
                "is missing: give the bracket as eq. 4's origin in tracker coordinates, or as a rigid tracker_to_bracket matrix",
            ))
        }
    })
}

/// The balls as the detector sees them and as they lie on the skin.
fn check_balls(
    path: &Path,
    radius: f64,
    image: &ImageGeometry,
    markers: &MarkersFile,
) -> Result<()> {
    let bad = |field: &str, why: &str| bad_field(path, field, why);
    // The balls as the detector sees them: at least half a pixel, at most 128 pixels in
    // radius along each image axis.
    let spacing_key = if matches!(image.map, ImageMap::Matrix(_)) {
        "image_to_probe"
    } else {
        "image.mm_per_px"
    };
    for (k, axis) in ["u", "v"].iter().enumerate() {
        let r = radius / image.mm_per_px[k];
        if !(crate::detect::markers::MIN_RADIUS_PX..=crate::detect::markers::MAX_RADIUS_PX)
            .contains(&r)
        {
            return Err(bad(
                spacing_key,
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
    for (name, list) in [("c1", &markers.c1), ("c2", &markers.c2)] {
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
    Ok(())
}

/// `dataset.json` for a geometry: what [`parse_meta`] reads back as the same geometry.
pub fn meta_json(meta: &DatasetMeta) -> String {
    let g = &meta.image;
    let (image, image_to_probe) = match g.map {
        ImageMap::Paper {
            origin_px,
            probe_thickness_mm,
        } => (
            ImageFile {
                width: g.width,
                height: g.height,
                mm_per_px: Some(g.mm_per_px),
                origin_px: Some(origin_px),
                probe_thickness_mm: Some(probe_thickness_mm),
            },
            None,
        ),
        ImageMap::Matrix(m) => (
            ImageFile {
                width: g.width,
                height: g.height,
                mm_per_px: None,
                origin_px: None,
                probe_thickness_mm: None,
            },
            Some(rows(&m)),
        ),
    };
    let (origin, matrix) = match meta.bracket {
        Bracket::Origin(o) => (Some(o), None),
        Bracket::Matrix(m) => (None, Some(rows(&m))),
    };
    let m = MetaFile {
        format: FORMAT.into(),
        image,
        image_to_probe,
        bracket_origin_in_tracker_mm: origin,
        tracker_to_bracket: matrix,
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
        tracker_lag_s: (meta.tracker_lag_s != 0.0 || meta.tracker_lag_known != LagKnown::Unknown)
            .then_some(meta.tracker_lag_s),
        tracker_lag_ci95_s: match meta.tracker_lag_known {
            LagKnown::Within(ci) => Some(ci),
            _ => None,
        },
        probe_transform: (meta.probe_transform != DEFAULT_PROBE_TRANSFORM)
            .then(|| meta.probe_transform.clone()),
        recordings: meta.recordings.as_ref().map(|r| {
            let file = |p: &Path| Value::from(p.to_string_lossy().into_owned());
            let mut o = serde_json::Map::new();
            for (k, rec) in ["1", "2"].iter().zip(r) {
                let v = match &rec.tracker {
                    None => file(&rec.video),
                    Some(t) => serde_json::json!({"video": file(&rec.video), "tracker": file(t)}),
                };
                o.insert(k.to_string(), v);
            }
            Value::Object(o)
        }),
        breathing: match &meta.breathing {
            PhaseRule::Index => None,
            PhaseRule::Motion => Some(serde_json::json!({"phase": "motion"})),
            PhaseRule::Signal { file, .. } => {
                Some(serde_json::json!({"phase": "signal", "signal": file.to_string_lossy()}))
            }
        },
    };
    serde_json::to_string_pretty(&m).unwrap_or_default()
}

#[path = "meta_values.rs"]
mod values;
pub use values::{breathing_csv, BREATHING_HEADER, DEFAULT_BREATHING_CSV, UNKNOWN_KEY};
use values::{matrix_value, recordings, rows, transform_name, unknown_keys};

#[cfg(test)]
#[path = "meta_tests.rs"]
mod tests;
