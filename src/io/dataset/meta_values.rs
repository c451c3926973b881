//! dataset.json's values that are more than a number — matrices (inline or a file beside
//! it), recordings, transform names — and the warning for a key sonocal does not know.

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;
use serde_json::Value;

use crate::error::{shown, Error, Result};
use crate::io::NotInside;
use crate::recording::Recording;

/// How a warning about a key dataset.json has and sonocal does not know begins.
pub const UNKNOWN_KEY: &str = "unknown key";

/// Every key dataset.json may have, by the object it sits in.
pub(super) const KNOWN_KEYS: &[(&str, &[&str])] = &[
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

/// `recordings`: `{"1": FILE, "2": FILE}`, each FILE a tracked sequence file or
/// `{"video": FILE, "tracker": FILE}`, names relative to the folder and inside it.
pub(super) fn recordings(v: &Value) -> std::result::Result<[Recording; 2], String> {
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
        if !crate::io::names_inside(rel) {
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
pub(super) fn transform_name(name: &str) -> std::result::Result<String, String> {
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
pub(super) fn matrix_value(
    path: &Path,
    field: &str,
    v: &Value,
    file_allowed: bool,
) -> Result<Matrix4<f64>> {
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
pub(super) fn matrix_file(path: &Path, field: &str, name: &str) -> Result<Matrix4<f64>> {
    let bad = |why: String| Error::file(path, format!("field `{field}`: {why}"));
    let folder = path.parent().unwrap_or(Path::new("."));
    let file = folder.join(name);
    let real = std::fs::canonicalize(folder).map_err(|e| Error::io(folder, e))?;
    let why = match crate::io::file_inside(folder, &real, Path::new(name)) {
        Ok(_) => None,
        Err(NotInside::Named) => Some(format!(
            "names {}: a file must be named relative to dataset.json's folder, inside it (no leading /, no ..)",
            shown(name)
        )),
        Err(NotInside::Missing) => Some(format!("names {}, which does not exist", file.display())),
        Err(NotInside::NotRegular) => Some(format!(
            "names {}, which is not a regular file",
            file.display()
        )),
        Err(NotInside::LeadsOut) => Some(format!(
            "names {}, which leads out of dataset.json's folder (a symbolic link): refused",
            file.display()
        )),
    };
    if let Some(why) = why {
        return Err(bad(why));
    }
    let text = crate::io::read_text(&file, crate::io::limits::PLUS_XML, "a matrix file")?;
    if text.trim_start().starts_with('<') {
        return crate::io::plus::image_to_probe_of(&file, &text);
    }
    let v: Value = serde_json::from_str(&text)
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
pub(super) fn unknown_keys(v: &Value) -> Vec<String> {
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
                "{UNKNOWN_KEY} {} is ignored{hint}",
                shown(&full(key))
            ));
        }
    }
    out
}

/// Levenshtein distance between two keys (characters).
pub(super) fn edit_distance(a: &str, b: &str) -> usize {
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

pub(super) fn rows(m: &Matrix4<f64>) -> Value {
    Value::Array(
        (0..4)
            .map(|r| Value::from((0..4).map(|c| m[(r, c)]).collect::<Vec<f64>>()))
            .collect(),
    )
}
