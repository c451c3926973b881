//! PLUS toolkit XML: the device-set configuration (the N-wire phantom's wires,
//! `Phantom → Reference`, the segmentation settings) and a freehand-calibration results
//! file (PLUS's `ImageToProbe`, its PRE3D statistics and its segmented dot positions per
//! frame). Element and attribute names are PLUS's (PlusLib configuration files); the
//! reading is this project's.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Matrix4, Vector3};

use crate::error::{Error, Result};

/// One wire of an N: its name (`"2:I2_f2"`) and end points in the phantom frame, mm.
#[derive(Debug, Clone, PartialEq)]
pub struct Wire {
    pub name: String,
    pub front: Vector3<f64>,
    pub back: Vector3<f64>,
}

/// PLUS's `Segmentation` element (the settings this engine uses).
#[derive(Debug, Clone, PartialEq)]
pub struct Segmentation {
    pub mm_per_px: f64,
    pub opening_radius_mm: f64,
    pub threshold_percent: f64,
    pub clip: Option<([usize; 2], [usize; 2])>,
    pub collinear_max_mm: f64,
    pub max_angle_difference_deg: f64,
    pub min_theta_deg: f64,
    pub max_theta_deg: f64,
    /// The brightest dots the N search considers (PLUS: 20; held to 3–60 so that the
    /// search over triples stays bounded).
    pub max_candidates: usize,
}

/// What a PLUS device-set configuration says about an N-wire calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct PlusConfig {
    /// Each N's three wires: first, diagonal (middle), last.
    pub patterns: Vec<[Wire; 3]>,
    pub phantom_to_reference: Matrix4<f64>,
    pub segmentation: Segmentation,
}

fn xml_err(path: &Path, msg: impl Into<String>) -> Error {
    Error::file(path, msg)
}

fn numbers(path: &Path, what: &str, text: &str, n: usize) -> Result<Vec<f64>> {
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|x| x.parse::<f64>().ok().filter(|v| v.is_finite()))
        .collect::<Option<_>>()
        .ok_or_else(|| xml_err(path, format!("{what} = {text:?}: numbers expected")))?;
    if v.len() != n {
        return Err(xml_err(
            path,
            format!("{what}: {} numbers, {n} expected", v.len()),
        ));
    }
    Ok(v)
}

fn matrix(path: &Path, what: &str, text: &str) -> Result<Matrix4<f64>> {
    Ok(Matrix4::from_row_slice(&numbers(path, what, text, 16)?))
}

fn parse_doc<'a>(path: &Path, text: &'a str) -> Result<roxmltree::Document<'a>> {
    roxmltree::Document::parse(text).map_err(|e| xml_err(path, format!("not XML: {e}")))
}

fn read_text(path: &Path) -> Result<String> {
    crate::io::read_text(path, crate::io::limits::PLUS_XML, "a PLUS XML file")
}

/// A transform element `<Transform From="A" To="B" Matrix="…"/>`, anywhere.
fn transform(
    doc: &roxmltree::Document<'_>,
    path: &Path,
    from: &str,
    to: &str,
) -> Result<Option<Matrix4<f64>>> {
    for n in doc.descendants().filter(|n| n.has_tag_name("Transform")) {
        if n.attribute("From") == Some(from) && n.attribute("To") == Some(to) {
            let m = n
                .attribute("Matrix")
                .ok_or_else(|| xml_err(path, format!("Transform {from} → {to} has no Matrix")))?;
            return matrix(path, &format!("Transform {from} → {to}"), m).map(Some);
        }
    }
    Ok(None)
}

/// The `ImageToProbe` of a PLUS XML file: a device set's `CoordinateDefinitions` after a
/// probe calibration, or fCal's `ProbeCalibrationResult` (`Transform From="Image"
/// To="Probe"`; a `From="Probe" To="Image"` one is inverted).
pub fn read_image_to_probe(path: &Path) -> Result<Matrix4<f64>> {
    image_to_probe_of(path, &read_text(path)?)
}

/// [`read_image_to_probe`] of a file's text already read.
pub fn image_to_probe_of(path: &Path, text: &str) -> Result<Matrix4<f64>> {
    let doc = parse_doc(path, text)?;
    if let Some(m) = transform(&doc, path, "Image", "Probe")? {
        return Ok(m);
    }
    if let Some(m) = transform(&doc, path, "Probe", "Image")? {
        return m.try_inverse().ok_or_else(|| {
            xml_err(
                path,
                "Transform Probe → Image is singular: it has no inverse",
            )
        });
    }
    Err(xml_err(
        path,
        "no Transform From=\"Image\" To=\"Probe\" (a device set holds one only after a probe calibration: run fCal, or `sonocal nwire`)",
    ))
}

/// A phantom coordinate farther than this is not a phantom, mm.
const MAX_PHANTOM_MM: f64 = 1e4;
/// A wire shorter than this has no direction, mm.
const MIN_WIRE_MM: f64 = 1.0;
/// The largest opening radius, px (the morphological opening's cost grows with its
/// square: PLUS's configurations use 3–5 px).
const MAX_OPENING_PX: f64 = 32.0;

/// Reads a PLUS device-set configuration.
pub fn read_config(path: &Path) -> Result<PlusConfig> {
    let text = read_text(path)?;
    let doc = parse_doc(path, &text)?;
    let mut patterns = Vec::new();
    for p in doc.descendants().filter(|n| n.has_tag_name("Pattern")) {
        if p.attribute("Type") != Some("NWire") {
            return Err(xml_err(
                path,
                format!(
                    "Pattern Type = {:?}: only NWire patterns are calibrated",
                    p.attribute("Type").unwrap_or("")
                ),
            ));
        }
        let mut wires = Vec::new();
        for w in p.children().filter(|n| n.has_tag_name("Wire")) {
            let name = w.attribute("Name").unwrap_or("").to_string();
            let end = |a: &str| -> Result<Vector3<f64>> {
                let t = w
                    .attribute(a)
                    .ok_or_else(|| xml_err(path, format!("wire {name:?} has no {a}")))?;
                let v = numbers(path, &format!("wire {name:?} {a}"), t, 3)?;
                Ok(Vector3::new(v[0], v[1], v[2]))
            };
            let (front, back) = (end("EndPointFront")?, end("EndPointBack")?);
            if front
                .iter()
                .chain(back.iter())
                .any(|c| c.abs() > MAX_PHANTOM_MM)
            {
                return Err(xml_err(
                    path,
                    format!(
                        "wire {}: an end point beyond {MAX_PHANTOM_MM} mm",
                        crate::error::shown(&name)
                    ),
                ));
            }
            if (back - front).norm() < MIN_WIRE_MM {
                return Err(xml_err(
                    path,
                    format!(
                        "wire {}: its ends are {:.4} mm apart; a wire is at least {MIN_WIRE_MM} mm long",
                        crate::error::shown(&name),
                        (back - front).norm()
                    ),
                ));
            }
            wires.push(Wire { front, back, name });
        }
        let n = wires.len();
        let w: [Wire; 3] = wires.try_into().map_err(|_| {
            xml_err(
                path,
                format!(
                    "NWire pattern {}: {n} wires, 3 expected",
                    patterns.len() + 1
                ),
            )
        })?;
        patterns.push(w);
    }
    if patterns.is_empty() {
        return Err(xml_err(path, "no NWire Pattern in PhantomDefinition"));
    }
    let phantom_to_reference = transform(&doc, path, "Phantom", "Reference")?
        .ok_or_else(|| xml_err(path, "no Transform From=\"Phantom\" To=\"Reference\""))?;
    crate::geometry::check_rigid(&phantom_to_reference).map_err(|m| {
        xml_err(
            path,
            format!("Transform From=\"Phantom\" To=\"Reference\": {m}"),
        )
    })?;
    let seg = doc
        .descendants()
        .find(|n| n.has_tag_name("Segmentation"))
        .ok_or_else(|| xml_err(path, "no Segmentation element"))?;
    // Every setting within a range that makes sense (docs/formats.md): a negative radius
    // or threshold used to change the answer, a radius of metres to burn a minute.
    let num = |a: &str, default: f64, lo: f64, hi: f64| -> Result<f64> {
        let v = match seg.attribute(a) {
            None => default,
            Some(t) => numbers(path, &format!("Segmentation {a}"), t, 1)?[0],
        };
        if !(lo..=hi).contains(&v) {
            return Err(xml_err(
                path,
                format!("Segmentation {a} = {v}: must be within [{lo}, {hi}]"),
            ));
        }
        Ok(v)
    };
    let pair = |a: &str| -> Result<Option<[usize; 2]>> {
        seg.attribute(a)
            .map(|t| {
                let v = numbers(path, &format!("Segmentation {a}"), t, 2)?;
                if v.iter().any(|x| *x < 0.0 || x.fract() != 0.0) {
                    return Err(xml_err(
                        path,
                        format!("Segmentation {a} = {t}: whole pixels expected"),
                    ));
                }
                Ok([v[0] as usize, v[1] as usize])
            })
            .transpose()
    };
    let clip = match (pair("ClipRectangleOrigin")?, pair("ClipRectangleSize")?) {
        (Some(o), Some(s)) => Some((o, s)),
        _ => None,
    };
    let mm_per_px = num("ApproximateSpacingMmPerPixel", 0.078, 1e-4, 10.0)?;
    if mm_per_px <= 0.0 {
        return Err(xml_err(
            path,
            "Segmentation ApproximateSpacingMmPerPixel must be positive",
        ));
    }
    let opening_radius_mm = num("MorphologicalOpeningCircleRadiusMm", 0.27, 0.0, 10.0)?;
    if opening_radius_mm / mm_per_px > MAX_OPENING_PX {
        return Err(xml_err(
            path,
            format!(
                "Segmentation MorphologicalOpeningCircleRadiusMm = {opening_radius_mm}: {:.0} px at {mm_per_px} mm/px; at most {MAX_OPENING_PX} px",
                opening_radius_mm / mm_per_px
            ),
        ));
    }
    let candidates = num("NumberOfMaximumFiducialPointCandidates", 20.0, 3.0, 60.0)?;
    if candidates.fract() != 0.0 {
        return Err(xml_err(
            path,
            format!("Segmentation NumberOfMaximumFiducialPointCandidates = {candidates}: a whole number expected"),
        ));
    }
    let segmentation = Segmentation {
        mm_per_px,
        opening_radius_mm,
        threshold_percent: num("ThresholdImagePercent", 10.0, 0.0, 100.0)?,
        clip,
        collinear_max_mm: num("CollinearPointsMaxDistanceFromLineMm", 0.6, 1e-3, 50.0)?,
        max_angle_difference_deg: num("MaxAngleDifferenceDegrees", 10.0, 0.0, 90.0)?,
        min_theta_deg: num("MinThetaDegrees", -70.0, -90.0, 90.0)?,
        max_theta_deg: num("MaxThetaDegrees", 70.0, -90.0, 90.0)?,
        max_candidates: candidates as usize,
    };
    if segmentation.min_theta_deg >= segmentation.max_theta_deg {
        return Err(xml_err(
            path,
            "Segmentation MinThetaDegrees must be below MaxThetaDegrees",
        ));
    }
    Ok(PlusConfig {
        patterns,
        phantom_to_reference,
        segmentation,
    })
}

/// Mean and standard deviation, mm.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
}

/// A PLUS freehand-calibration results file.
#[derive(Debug, Clone, PartialEq)]
pub struct PlusResults {
    pub image_to_probe: Matrix4<f64>,
    pub pre3d_validation: Option<MeanStd>,
    pub pre3d_calibration: Option<MeanStd>,
    /// PLUS's segmentation of the calibration recording, by frame index.
    pub calibration_points: BTreeMap<usize, SegmentedFrame>,
    pub validation_points: BTreeMap<usize, SegmentedFrame>,
}

/// One frame of PLUS's segmentation: its timestamp (s, as PLUS printed it) and the dots
/// (wire name, u, v in px).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SegmentedFrame {
    pub timestamp_s: Option<f64>,
    pub points: Vec<(String, [f64; 2])>,
}

impl PlusResults {
    /// The section (calibration or validation) whose first frame has `timestamp_s`
    /// (within 5 ms, PLUS prints milliseconds): which recording a file is.
    pub fn section_at(
        &self,
        timestamp_s: f64,
    ) -> Option<(&'static str, &BTreeMap<usize, SegmentedFrame>)> {
        [
            ("calibration", &self.calibration_points),
            ("validation", &self.validation_points),
        ]
        .into_iter()
        .find(|(_, m)| {
            m.get(&0)
                .and_then(|f| f.timestamp_s)
                .is_some_and(|t| (t - timestamp_s).abs() <= 5e-3)
        })
    }
}

fn points(
    path: &Path,
    doc: &roxmltree::Document<'_>,
    section: &str,
) -> Result<BTreeMap<usize, SegmentedFrame>> {
    let mut out = BTreeMap::new();
    let Some(sec) = doc.descendants().find(|n| n.has_tag_name(section)) else {
        return Ok(out);
    };
    for f in sec.children().filter(|n| n.has_tag_name("Frame")) {
        let idx: usize = f
            .attribute("Index")
            .and_then(|i| i.parse().ok())
            .ok_or_else(|| xml_err(path, format!("{section}: a Frame without a whole Index")))?;
        let Some(seg) = f.children().find(|n| n.has_tag_name("SegmentedPoints")) else {
            continue;
        };
        let mut pts = Vec::new();
        for p in seg.children().filter(|n| n.has_tag_name("Point")) {
            let pos = p.attribute("Position").unwrap_or("");
            let v = numbers(
                path,
                &format!("{section} frame {idx} Point Position"),
                pos,
                3,
            )?;
            pts.push((
                p.attribute("WireName").unwrap_or("").to_string(),
                [v[0], v[1]],
            ));
        }
        let timestamp_s = f
            .children()
            .find(|n| n.has_tag_name("TrackedFrame"))
            .and_then(|t| t.attribute("Timestamp"))
            .and_then(|t| t.parse::<f64>().ok());
        out.insert(
            idx,
            SegmentedFrame {
                timestamp_s,
                points: pts,
            },
        );
    }
    Ok(out)
}

/// Reads a PLUS `ProbeCalibrationResult` file.
pub fn read_results(path: &Path) -> Result<PlusResults> {
    let text = read_text(path)?;
    let doc = parse_doc(path, &text)?;
    let image_to_probe = transform(&doc, path, "Image", "Probe")?
        .ok_or_else(|| xml_err(path, "no Transform From=\"Image\" To=\"Probe\""))?;
    let stats = doc
        .descendants()
        .find(|n| n.has_tag_name("ReprojectionError3DStatistics"));
    let ms = |m: &str, s: &str| -> Option<MeanStd> {
        let n = stats?;
        Some(MeanStd {
            mean: n.attribute(m)?.parse().ok()?,
            std: n.attribute(s)?.parse().ok()?,
        })
    };
    Ok(PlusResults {
        image_to_probe,
        pre3d_validation: ms("ValidationMeanMm", "ValidationStdDevMm"),
        pre3d_calibration: ms("CalibrationMeanMm", "CalibrationStdDevMm"),
        calibration_points: points(path, &doc, "CalibrationData")?,
        validation_points: points(path, &doc, "ValidationData")?,
    })
}
