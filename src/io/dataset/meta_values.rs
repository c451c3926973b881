//! dataset.json's values that are more than a number — matrices (inline or a file beside
//! it), recordings, transform names — and the warning for a key sonocal does not know.

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;
use serde_json::Value;

use crate::error::{shown, Error, Result};
use crate::io::NotInside;
use crate::recording::{PhaseRule, Recording};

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
            "tracker_lag_ci95_s",
            "probe_transform",
            "recordings",
            "breathing",
        ],
    ),
    ("breathing", &["phase", "signal"]),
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

/// The name `breathing.signal` has unless dataset.json gives another.
pub const DEFAULT_BREATHING_CSV: &str = "breathing.csv";
/// The header `breathing.csv` begins with.
pub const BREATHING_HEADER: &str = "timestamp_s,value";

/// `breathing`: `{"phase": "index" | "motion" | "signal", "signal": FILE}` (FILE only for
/// `signal`, default `breathing.csv`, read from beside dataset.json).
pub(super) fn breathing(path: &Path, v: &Value) -> Result<PhaseRule> {
    let bad = |why: String| Error::file(path, format!("field `breathing`: {why}"));
    let Some(obj) = v.as_object() else {
        return Err(bad(
            "must be an object: {\"phase\": \"index\" | \"motion\" | \"signal\"}".into(),
        ));
    };
    let phase = match obj.get("phase") {
        None => "index",
        Some(Value::String(s)) => s.as_str(),
        Some(other) => return Err(bad(format!("`phase` is {other}; it must be a string"))),
    };
    let signal = obj.get("signal");
    let rule = match phase {
        "index" => PhaseRule::Index,
        "motion" => PhaseRule::Motion,
        "signal" => {
            let name = match signal {
                None => DEFAULT_BREATHING_CSV,
                Some(Value::String(s)) => s.as_str(),
                Some(_) => return Err(bad("`signal` must be a file name".into())),
            };
            let file = inside(path, "breathing.signal", name)?;
            PhaseRule::Signal {
                file: PathBuf::from(name),
                samples: std::sync::Arc::new(breathing_csv(&file)?),
            }
        }
        other => {
            return Err(bad(format!(
                "`phase` is {}; it is \"index\" (phase = frame mod frames_per_cycle), \"motion\" (breaths found in the markers' motion) or \"signal\" (breaths found in breathing.csv)",
                shown(other)
            )))
        }
    };
    if signal.is_some() && !matches!(rule, PhaseRule::Signal { .. }) {
        return Err(bad(format!(
            "`signal` is given with phase {}: a breathing signal is read only with \"phase\": \"signal\"",
            shown(phase)
        )));
    }
    Ok(rule)
}

/// `breathing.csv`: the header [`BREATHING_HEADER`], then `timestamp_s,value` rows, finite,
/// strictly increasing in time, at least two.
pub fn breathing_csv(file: &Path) -> Result<Vec<[f64; 2]>> {
    let text = crate::io::read_text(file, crate::io::limits::BREATHING_CSV, "breathing.csv")?;
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h.trim().trim_start_matches('\u{feff}') == BREATHING_HEADER => {}
        _ => {
            return Err(Error::line(
                file,
                1,
                format!("the header must be `{BREATHING_HEADER}`"),
            ))
        }
    }
    let mut out: Vec<[f64; 2]> = Vec::new();
    for (i, line) in lines {
        let n = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let cols: Vec<&str> = line.split(',').map(str::trim).collect();
        let num = |k: usize, what: &str| -> Result<f64> {
            cols.get(k)
                .and_then(|c| c.parse::<f64>().ok())
                .filter(|x| x.is_finite())
                .ok_or_else(|| Error::line(file, n, format!("{what} is not a finite number")))
        };
        if cols.len() != 2 {
            return Err(Error::line(
                file,
                n,
                format!("has {} columns; a row is timestamp_s,value", cols.len()),
            ));
        }
        let t = num(0, "timestamp_s")?;
        let v = num(1, "value")?;
        if t.abs() > crate::recording::MAX_TIMESTAMP_S {
            return Err(Error::line(file, n, "timestamp_s is out of range"));
        }
        if let Some(last) = out.last() {
            if t <= last[0] {
                return Err(Error::line(
                    file,
                    n,
                    format!(
                        "timestamp_s {t} is not after the row before ({}): rows are in time order, one per instant",
                        last[0]
                    ),
                ));
            }
        }
        out.push([t, v]);
    }
    if out.len() < 2 {
        return Err(Error::file(
            file,
            "holds fewer than two samples: a breathing signal needs its breaths",
        ));
    }
    Ok(out)
}

/// A file named in dataset.json, beside it and inside its folder (as frames.csv's files).
fn inside(path: &Path, field: &str, name: &str) -> Result<PathBuf> {
    let folder = path.parent().unwrap_or(Path::new("."));
    let file = folder.join(name);
    let real = std::fs::canonicalize(folder).map_err(|e| Error::io(folder, e))?;
    let why = match crate::io::file_inside(folder, &real, Path::new(name)) {
        Ok(_) => return Ok(file),
        Err(NotInside::Named) => format!(
            "names {}: a file must be named relative to dataset.json's folder, inside it (no leading /, no ..)",
            shown(name)
        ),
        Err(NotInside::Missing) => format!("names {}, which does not exist", file.display()),
        Err(NotInside::NotRegular) => {
            format!("names {}, which is not a regular file", file.display())
        }
        Err(NotInside::LeadsOut) => format!(
            "names {}, which leads out of dataset.json's folder (a symbolic link): refused",
            file.display()
        ),
    };
    Err(Error::file(path, format!("field `{field}`: {why}")))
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
    let file = inside(path, field, name)?;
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
