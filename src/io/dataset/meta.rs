//! `dataset.json`: the rig's geometry and acquisition (docs/formats.md), parsed and checked
//! key by key, and written back.
//!
//! The image → probe map is either the paper's eq. 6 (`image.mm_per_px`, `origin_px`,
//! `probe_thickness_mm`) or a probe calibration's `image_to_probe` matrix; the bracket either
//! eq. 4's `bracket_origin_in_tracker_mm` or a rigid `tracker_to_bracket` matrix. Keys sonocal
//! does not know are warned about, naming the closest known one.

use std::path::{Component, Path, PathBuf};

use nalgebra::Matrix4;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{shown, shown_number, Error, Result};
use crate::geometry::{check_rigid, Bracket, ImageGeometry, ImageMap, MAX_COORDINATE_MM};
use crate::recording::{
    DatasetMeta, Recording, DEFAULT_BALL_RADIUS_MM, DEFAULT_MAX_POSE_GAP_S,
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
    probe_transform: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    recordings: Option<Value>,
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

/// Every key dataset.json may have, by the object it sits in.
const KNOWN_KEYS: &[(&str, &[&str])] = &[
    (
        "",
        &[
            "format",
            "image",
            "image_to_probe",
            "bracket_origin_in_tracker_mm",
            "tracker_to_bracket",
            "bracket_to_breast_translation_mm",
            "markers_mm",
            "fps",
            "frames_per_cycle",
            "max_pose_gap_s",
            "ball_radius_mm",
            "tracker_lag_s",
            "probe_transform",
            "recordings",
        ],
    ),
    (
        "image",
        &[
            "width",
            "height",
            "mm_per_px",
            "origin_px",
            "probe_thickness_mm",
        ],
    ),
    ("markers_mm", &["c1", "c2"]),
];

/// Parses and checks `dataset.json`; unknown keys are ignored (see [`parse_meta_warned`]).
pub fn parse_meta(path: &Path, text: &str) -> Result<DatasetMeta> {
    parse_meta_warned(path, text).map(|(m, _)| m)
}

/// Parses and checks `dataset.json`, with a warning for every key sonocal does not know
/// (naming the closest known one: a misspelled optional key is otherwise silently its
/// default). A matrix given as a file name is read from beside `path`.
pub fn parse_meta_warned(path: &Path, text: &str) -> Result<(DatasetMeta, Vec<String>)> {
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
    let warnings = serde_json::from_str::<Value>(text)
        .map(|v| unknown_keys(&v))
        .unwrap_or_default();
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
    let image = match (&m.image_to_probe, &m.image) {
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
    };
    let bracket = match (&m.bracket_origin_in_tracker_mm, &m.tracker_to_bracket) {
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
    };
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
    let recordings = match &m.recordings {
        None => None,
        Some(v) => Some(recordings(v).map_err(|why| bad("recordings", &why))?),
    };
    let probe_transform = match &m.probe_transform {
        None => DEFAULT_PROBE_TRANSFORM.to_string(),
        Some(name) => transform_name(name).map_err(|why| bad("probe_transform", &why))?,
    };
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
            probe_transform,
            recordings,
        },
        warnings,
    ))
}

/// `recordings`: `{"1": FILE, "2": FILE}`, each FILE a tracked sequence file or
/// `{"video": FILE, "tracker": FILE}`, names relative to the folder and inside it.
fn recordings(v: &Value) -> std::result::Result<[Recording; 2], String> {
    let Some(obj) = v.as_object() else {
        return Err(
            "must be an object naming each curve's recording: {\"1\": \"c1.igs.mha\", \"2\": \"c2.igs.mha\"}"
                .into(),
        );
    };
    if let Some(k) = obj.keys().find(|k| *k != "1" && *k != "2") {
        return Err(format!(
            "names curve {}: the curves are \"1\" (C1) and \"2\" (C2)",
            shown(k)
        ));
    }
    let name = |curve: &str, what: &str, v: &Value| -> std::result::Result<PathBuf, String> {
        let Some(s) = v.as_str() else {
            return Err(format!("curve {curve}'s {what} must be a file name"));
        };
        let rel = Path::new(s);
        if s.is_empty()
            || !rel
                .components()
                .all(|c| matches!(c, Component::Normal(_) | Component::CurDir))
        {
            return Err(format!(
                "curve {curve}'s {what} is {}: a file named relative to the dataset folder, inside it (no leading /, no ..)",
                shown(s)
            ));
        }
        Ok(rel.to_path_buf())
    };
    let one = |curve: &str| -> std::result::Result<Recording, String> {
        match obj.get(curve) {
            None => Err(format!(
                "names no recording for curve {curve}: both curves are needed, each its own recording (a PLUS recording holds one curve)"
            )),
            Some(v @ Value::String(_)) => Ok(Recording {
                video: name(curve, "recording", v)?,
                tracker: None,
            }),
            Some(Value::Object(o)) => {
                if let Some(k) = o.keys().find(|k| *k != "video" && *k != "tracker") {
                    return Err(format!(
                        "curve {curve} has {}: a recording is a file, or {{\"video\": FILE, \"tracker\": FILE}}",
                        shown(k)
                    ));
                }
                Ok(Recording {
                    video: name(
                        curve,
                        "video",
                        o.get("video").unwrap_or(&Value::Null),
                    )?,
                    tracker: o
                        .get("tracker")
                        .map(|t| name(curve, "tracker", t))
                        .transpose()?,
                })
            }
            Some(_) => Err(format!(
                "curve {curve}'s recording must be a file name, or {{\"video\": FILE, \"tracker\": FILE}}"
            )),
        }
    };
    Ok([one("1")?, one("2")?])
}

/// A PLUS transform name (`ProbeToReference`; a trailing `Transform`, as the sequence
/// file's field has it, is taken off).
fn transform_name(name: &str) -> std::result::Result<String, String> {
    let n = name.strip_suffix("Transform").unwrap_or(name);
    let ok = !n.is_empty()
        && n.len() <= 64
        && n.chars().all(|c| c.is_ascii_alphanumeric())
        && n.chars().next().is_some_and(|c| c.is_ascii_alphabetic())
        && n.find("To").is_some_and(|i| i > 0 && i + 2 < n.len());
    if ok {
        Ok(n.to_string())
    } else {
        Err(format!(
            "is {}; it must name a PLUS transform `<From>To<To>` (letters and digits, at most 64), e.g. \"ProbeToReference\"",
            shown(name)
        ))
    }
}

/// A 4×4 matrix given as 4 rows of 4 numbers or 16 numbers row-major; for
/// `image_to_probe` also a file name beside dataset.json: a PLUS XML (device set or
/// calibration result) or a `sonocal nwire --json` result.
fn matrix_value(path: &Path, field: &str, v: &Value, file_allowed: bool) -> Result<Matrix4<f64>> {
    let bad = |why: String| Error::file(path, format!("field `{field}`: {why}"));
    let nums = |xs: &[Value]| -> Option<Vec<f64>> { xs.iter().map(Value::as_f64).collect() };
    match v {
        Value::Array(rows) if rows.len() == 4 && rows.iter().all(Value::is_array) => {
            let mut flat = Vec::with_capacity(16);
            for (r, row) in rows.iter().enumerate() {
                let row = row.as_array().map(Vec::as_slice).unwrap_or_default();
                match nums(row) {
                    Some(xs) if xs.len() == 4 => flat.extend(xs),
                    _ => {
                        return Err(bad(format!(
                            "row {} is not 4 numbers (a matrix is 4 rows of 4 numbers, or 16 numbers row-major)",
                            r + 1
                        )))
                    }
                }
            }
            Ok(Matrix4::from_row_slice(&flat))
        }
        Value::Array(xs) if xs.len() == 16 => match nums(xs) {
            Some(flat) => Ok(Matrix4::from_row_slice(&flat)),
            None => Err(bad("holds something that is not a number".into())),
        },
        Value::String(name) if file_allowed => matrix_file(path, field, name),
        _ => Err(bad(format!(
            "must be 4 rows of 4 numbers, or 16 numbers row-major{}",
            if file_allowed {
                ", or the name of a file beside dataset.json (a PLUS XML with ImageToProbe, or `sonocal nwire --json`'s result)"
            } else {
                ""
            }
        ))),
    }
}

/// `image_to_probe` from a file beside dataset.json (inside its folder, as frames.csv's files).
fn matrix_file(path: &Path, field: &str, name: &str) -> Result<Matrix4<f64>> {
    let bad = |why: String| Error::file(path, format!("field `{field}`: {why}"));
    let rel = Path::new(name);
    if name.is_empty()
        || !rel
            .components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err(bad(format!(
            "names {}: a file must be named relative to dataset.json's folder, inside it (no leading /, no ..)",
            shown(name)
        )));
    }
    let folder = path.parent().unwrap_or(Path::new("."));
    let file = folder.join(rel);
    let inside = std::fs::canonicalize(folder)
        .ok()
        .zip(std::fs::canonicalize(&file).ok())
        .is_some_and(|(f, p)| p.starts_with(f));
    if !inside {
        return Err(bad(format!(
            "names {}, which {}",
            file.display(),
            if file.exists() {
                "leads out of dataset.json's folder (a symbolic link): refused"
            } else {
                "does not exist"
            }
        )));
    }
    let text_head = crate::io::read_text(&file, crate::io::limits::PLUS_XML, "a matrix file")?;
    if text_head.trim_start().starts_with('<') {
        return crate::io::plus::read_image_to_probe(&file);
    }
    let v: Value = serde_json::from_str(&text_head)
        .map_err(|e| Error::line(&file, e.line().max(1), format!("not JSON or XML: {e}")))?;
    match v.get("image_to_probe") {
        Some(m) => matrix_value(&file, "image_to_probe", m, false),
        None => Err(Error::file(
            &file,
            "has no `image_to_probe` (a `sonocal nwire --json` result has one)",
        )),
    }
}

/// Warnings for keys dataset.json has that sonocal does not know.
fn unknown_keys(v: &Value) -> Vec<String> {
    let mut out = Vec::new();
    for (at, known) in KNOWN_KEYS {
        let obj = if at.is_empty() {
            v.as_object()
        } else {
            v.get(at).and_then(Value::as_object)
        };
        let Some(obj) = obj else { continue };
        for key in obj.keys().filter(|k| !known.contains(&k.as_str())) {
            let full = |k: &str| {
                if at.is_empty() {
                    k.to_string()
                } else {
                    format!("{at}.{k}")
                }
            };
            // The closest known key anywhere in the file (a key may also sit at the wrong level).
            let closest = KNOWN_KEYS
                .iter()
                .flat_map(|(a, ks)| {
                    ks.iter().map(move |k| {
                        (
                            if a.is_empty() {
                                k.to_string()
                            } else {
                                format!("{a}.{k}")
                            },
                            edit_distance(key, k),
                        )
                    })
                })
                .min_by_key(|(_, d)| *d);
            let hint = match closest {
                Some((name, d)) if d <= (key.len() / 3).max(2) => {
                    format!("; did you mean `{name}`?")
                }
                _ => String::new(),
            };
            out.push(format!(
                "unknown key {} is ignored{hint}",
                shown(&full(key))
            ));
        }
    }
    out
}

/// Levenshtein distance between two keys (characters).
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut prev = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let cur = row[j + 1];
            row[j + 1] = (prev + usize::from(ca != cb)).min(row[j] + 1).min(cur + 1);
            prev = cur;
        }
    }
    row[b.len()]
}

fn rows(m: &Matrix4<f64>) -> Value {
    Value::Array(
        (0..4)
            .map(|r| Value::from((0..4).map(|c| m[(r, c)]).collect::<Vec<f64>>()))
            .collect(),
    )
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
        tracker_lag_s: (meta.tracker_lag_s != 0.0).then_some(meta.tracker_lag_s),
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
    };
    serde_json::to_string_pretty(&m).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;

    #[test]
    fn closest_key_is_named() {
        let v: Value = serde_json::json!({"ball_radius": 1.0, "image": {"mm_per_pix": [1, 1]}, "zzz_qqq_www": 1});
        let w = unknown_keys(&v);
        assert!(
            w.iter()
                .any(|w| w.contains("\"ball_radius\"") && w.contains("`ball_radius_mm`")),
            "{w:?}"
        );
        assert!(
            w.iter()
                .any(|w| w.contains("\"image.mm_per_pix\"") && w.contains("`image.mm_per_px`")),
            "{w:?}"
        );
        assert!(
            w.iter()
                .any(|w| w.contains("zzz_qqq_www") && !w.contains("did you mean")),
            "{w:?}"
        );
        assert_eq!(edit_distance("kitten", "sitting"), 3);
    }

    fn with(edit: impl Fn(&mut Value)) -> Result<(DatasetMeta, Vec<String>)> {
        let mut v: Value =
            serde_json::from_str(&meta_json(&DatasetMeta::paper_default())).expect("json");
        edit(&mut v);
        parse_meta_warned(Path::new("dataset.json"), &v.to_string())
    }

    fn angled(scale: [f64; 3]) -> Matrix4<f64> {
        let r = nalgebra::Rotation3::from_euler_angles(0.3, -0.5, 1.2);
        let mut m = Matrix4::identity();
        for c in 0..3 {
            for k in 0..3 {
                m[(k, c)] = r[(k, c)] * scale[c];
            }
        }
        m[(0, 3)] = 12.5;
        m[(1, 3)] = -40.0;
        m[(2, 3)] = 7.0;
        m
    }

    fn to_matrix_geometry(v: &mut Value, m: &Matrix4<f64>) {
        let img = v["image"].as_object_mut().expect("image");
        img.remove("mm_per_px");
        img.remove("origin_px");
        img.remove("probe_thickness_mm");
        v["image_to_probe"] = rows(m);
    }

    #[test]
    fn a_probe_calibration_matrix_is_the_geometry() {
        let m = angled([0.078, 0.0736, 0.076]);
        let (meta, w) = with(|v| to_matrix_geometry(v, &m)).expect("matrix geometry");
        assert!(w.is_empty(), "{w:?}");
        assert_eq!(meta.image.map, ImageMap::Matrix(m));
        assert!((meta.image.mm_per_px[0] - 0.078).abs() < 1e-12);
        assert!((meta.image.mm_per_px[1] - 0.0736).abs() < 1e-12);
        // Written back, read back: the same geometry.
        let again = parse_meta(Path::new("d.json"), &meta_json(&meta)).expect("round trip");
        assert_eq!(again, meta);
        // 16 numbers row-major, as `sonocal nwire --json` writes it.
        let flat: Vec<f64> = (0..16).map(|i| m[(i / 4, i % 4)]).collect();
        let (meta16, _) = with(|v| {
            to_matrix_geometry(v, &m);
            v["image_to_probe"] = Value::from(flat.clone());
        })
        .expect("flat");
        assert_eq!(meta16.image, meta.image);
        // A pixel maps through the matrix at z = 0, and back.
        let p = meta.image.image_to_probe() * meta.image.pixel_point(100.0, 200.0);
        let back = meta
            .image
            .probe_to_image(&nalgebra::Vector3::new(p.x, p.y, p.z));
        assert!((back[0] - 100.0).abs() < 1e-9 && (back[1] - 200.0).abs() < 1e-9);
        assert!(back[2].abs() < 1e-9);
    }

    #[test]
    fn a_matrix_that_is_not_a_probe_calibration_is_refused() {
        let err = |m: Matrix4<f64>| {
            with(|v| to_matrix_geometry(v, &m))
                .expect_err("refused")
                .to_string()
        };
        let mut shear = angled([0.1, 0.1, 0.1]);
        for k in 0..3 {
            shear[(k, 1)] += 0.02 * shear[(k, 0)];
        }
        let e = err(shear);
        assert!(
            e.contains("field `image_to_probe`") && e.contains("columns 1 and 2 are 1.146°"),
            "{e}"
        );
        let mut mirror = angled([0.1, 0.1, 0.1]);
        for k in 0..3 {
            mirror[(k, 2)] = -mirror[(k, 2)];
        }
        assert!(err(mirror).contains("mirrors"), "{}", err(mirror));
        let mut flat = angled([0.1, 0.1, 0.1]);
        for k in 0..3 {
            flat[(k, 2)] = 0.0;
        }
        assert!(err(flat).contains("column 3 is zero"), "{}", err(flat));
        let mut projective = angled([0.1, 0.1, 0.1]);
        projective[(3, 0)] = 0.001;
        assert!(err(projective).contains("last row"), "{}", err(projective));
        // Both maps at once: which one is meant is not guessed.
        let e = with(|v| v["image_to_probe"] = rows(&angled([0.1, 0.1, 0.1])))
            .expect_err("both")
            .to_string();
        assert!(e.contains("replaces eq. 6's three"), "{e}");
        // A pixel spacing that makes the balls too small or large for the detector names it.
        let e = err(angled([2.5, 2.5, 2.5]));
        assert!(
            e.contains("field `image_to_probe`") && e.contains("px along u"),
            "{e}"
        );
    }

    #[test]
    fn a_tracked_bracket_and_a_measured_lag() {
        let b = Pose {
            rotation: nalgebra::UnitQuaternion::from_euler_angles(0.1, 0.2, 2.0),
            translation: nalgebra::Vector3::new(-300.0, 20.0, 1500.0),
        }
        .matrix();
        let (meta, _) = with(|v| {
            v.as_object_mut()
                .expect("top")
                .remove("bracket_origin_in_tracker_mm");
            v["tracker_to_bracket"] = rows(&b);
            v["tracker_lag_s"] = Value::from(0.065);
            v["probe_transform"] = Value::from("ProbeToReference");
        })
        .expect("bracket matrix");
        assert_eq!(meta.bracket, Bracket::Matrix(b));
        assert_eq!(meta.tracker_lag_s, 0.065);
        assert_eq!(meta.probe_transform, "ProbeToReference");
        assert_eq!(meta.tracker_time(1.0), 0.935);
        let again = parse_meta(Path::new("d.json"), &meta_json(&meta)).expect("round trip");
        assert_eq!(again, meta);
        let scaled = b * 1.01;
        let mut scaled = scaled;
        scaled[(3, 3)] = 1.0;
        let e = with(|v| {
            v.as_object_mut()
                .expect("top")
                .remove("bracket_origin_in_tracker_mm");
            v["tracker_to_bracket"] = rows(&scaled);
        })
        .expect_err("scaled")
        .to_string();
        assert!(
            e.contains("field `tracker_to_bracket`") && e.contains("not rigid"),
            "{e}"
        );
        let e = with(|v| v["tracker_to_bracket"] = rows(&b))
            .expect_err("both")
            .to_string();
        assert!(e.contains("keep one of the two"), "{e}");
        let e = with(|v| v["tracker_lag_s"] = Value::from(3.0))
            .expect_err("lag")
            .to_string();
        assert!(e.contains("field `tracker_lag_s`"), "{e}");
    }

    #[test]
    fn recordings_name_both_curves_inside_the_folder() {
        let (meta, _) = with(|v| {
            v["recordings"] = serde_json::json!({"1": "c1.igs.mha",
                "2": {"video": "v.igs.mha", "tracker": "sub/t.igs.mha"}})
        })
        .expect("recordings");
        let r = meta.recordings.clone().expect("some");
        assert_eq!(r[0].video, PathBuf::from("c1.igs.mha"));
        assert_eq!(r[1].tracker, Some(PathBuf::from("sub/t.igs.mha")));
        let again = parse_meta(Path::new("d.json"), &meta_json(&meta)).expect("round trip");
        assert_eq!(again, meta);
        for (bad, says) in [
            (
                serde_json::json!({"1": "c1.igs.mha"}),
                "no recording for curve 2",
            ),
            (
                serde_json::json!({"1": "a", "2": "b", "3": "c"}),
                "curve \"3\"",
            ),
            (serde_json::json!({"1": "../a.mha", "2": "b"}), "inside it"),
            (
                serde_json::json!({"1": "/abs/a.mha", "2": "b"}),
                "inside it",
            ),
            (
                serde_json::json!({"1": {"video": "a", "trakcer": "t"}, "2": "b"}),
                "\"trakcer\"",
            ),
            (serde_json::json!(["a", "b"]), "must be an object"),
        ] {
            let e = with(|v| v["recordings"] = bad.clone())
                .expect_err("refused")
                .to_string();
            assert!(e.contains("field `recordings`") && e.contains(says), "{e}");
        }
    }

    #[test]
    fn transform_names() {
        assert_eq!(
            transform_name("ProbeToReference").unwrap(),
            "ProbeToReference"
        );
        assert_eq!(
            transform_name("ProbeToReferenceTransform").unwrap(),
            "ProbeToReference"
        );
        for bad in [
            "",
            "Probe",
            "ToReference",
            "ProbeTo",
            "Probe To Ref",
            "1ToX",
        ] {
            assert!(transform_name(bad).is_err(), "{bad}");
        }
    }
}
