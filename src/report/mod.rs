//! The output: the result file (docs/formats.md), the tables the command line prints,
//! the figures ([`figures`] drawn with [`plot`]) and the paper's printed example
//! ([`paper`]). Uses the calibration's results and the stages below; only bench and the
//! command line use it.

use serde_json::{json, Value};

pub mod figures;
pub mod paper;
pub mod plot;

pub use figures::{detections_figure, marker_error_figure, theta_figure};

use crate::calibrate::estimate::{Estimated, ParamEstimate};
use crate::calibrate::eval::CrTre;
use crate::calibrate::{Calibration, MarkerRow};
use crate::geometry::describe_rotation;
use crate::recording::Dataset;

/// Format tag of the result file.
pub const RESULT_FORMAT: &str = "sonocal-result/1";

fn matrix16(m: &nalgebra::Matrix4<f64>) -> Vec<f64> {
    (0..4)
        .flat_map(|r| (0..4).map(move |c| m[(r, c)]))
        .collect()
}

fn crtre(e: &Option<CrTre>) -> Value {
    match e {
        Some(e) => {
            let mut v = json!({ "cr_mm": e.cr_mm, "tre_mm": e.tre_mm, "markers": e.markers });
            if let (Some(c), Some(t)) = (e.cr_ci95_mm, e.tre_ci95_mm) {
                v["cr_ci95_mm"] = json!(c);
                v["tre_ci95_mm"] = json!(t);
            }
            v
        }
        None => Value::Null,
    }
}

/// The result (docs/formats.md) as JSON.
pub fn result_json(ds: &Dataset, cal: &Calibration) -> Value {
    let cfg = &cal.config;
    let unc = cal.uncertainty.as_ref();
    let phases: Vec<Value> = cal
        .phases
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let markers = |s: usize| -> Value {
                match p.frames[s] {
                    Some(fi) => json!(cal.frames[fi].markers),
                    None => Value::Null,
                }
            };
            let frame_no = |s: usize| p.frames[s].map(|fi| cal.frames[fi].frame);
            let mut v = json!({
                "cycle": p.cycle,
                "phase": p.phase,
                "frames": { "1": frame_no(0), "2": frame_no(1) },
                "markers_px": { "1": markers(0), "2": markers(1) },
                "solved": p.solution.is_some(),
            });
            if let (Some(s), Some(obj)) = (&p.solution, v.as_object_mut()) {
                let (theta, axis, rv) = describe_rotation(cfg.rotation, &s.params);
                obj.insert("theta_rad".into(), json!(theta));
                obj.insert("axis".into(), json!(axis));
                obj.insert("rotation_vector".into(), json!(rv));
                obj.insert("params".into(), json!(s.params));
                obj.insert("fitness".into(), json!(s.fitness));
                obj.insert("fitness_swarm".into(), json!(s.fitness_swarm));
                obj.insert("iterations".into(), json!(s.iterations));
                obj.insert("refine_iterations".into(), json!(s.refine_iterations));
                obj.insert("swarm_restarts".into(), json!(s.restarts));
                obj.insert("stop".into(), json!(s.stop.name()));
                let itb = |seq: u8| cal.image_to_breast(ds, p, seq).map(|m| matrix16(&m));
                obj.insert(
                    "image_to_breast".into(),
                    json!({ "1": itb(1), "2": itb(2) }),
                );
                if let Some(Some(u)) = unc.and_then(|u| u.phases.get(k)) {
                    obj.insert("rotation_sigma_deg".into(), json!(u.rotation_sigma_deg));
                    obj.insert("rotation_ci95_deg".into(), json!(u.rotation_ci95_deg));
                    obj.insert("rotation_cov_rad2".into(), json!(u.rotation_cov_rad2));
                }
            }
            v
        })
        .collect();
    let short: Vec<Value> = cal
        .frames_short()
        .map(|f| json!({ "sequence": f.sequence, "frame": f.frame, "found": f.found(), "expected": f.markers.len(), "detected": f.detected }))
        .collect();
    let mut out = json!({
        "format": RESULT_FORMAT,
        "detector": cfg.detector.name(),
        "fitness_mode": cfg.fitness.name(),
        "rotation_mode": cfg.rotation.name(),
        "backend": cal.backend.name,
        "backend_stages": cal.backend.stages,
        "seed": cfg.seed,
        "refine": cfg.refine,
        "swarm": cfg.swarm,
        "dataset": ds.root.as_ref().map(|p| p.display().to_string()),
        "phases": phases,
        "frames_with_missing_markers": short,
        "evaluation": {
            "leave_one_phase_out": crtre(&cal.evaluation.leave_one_phase_out),
            "markers": cal.evaluation.markers,
        },
        "warnings": ds.warnings.iter().chain(&cal.warnings).collect::<Vec<_>>(),
    });
    if let Some(e) = &cal.estimated {
        out["estimated"] = estimated_json(e);
    }
    // The clock: the lag dataset.json gives, what the estimate added, and the frames' tracker
    // time in use (t − total).
    let given = ds.meta.tracker_lag_s;
    let beyond = cal.estimated.as_ref().map_or(0.0, |e| e.applied()[1]);
    out["tracker_lag_s"] = json!({ "given": given, "estimated": beyond, "total": given + beyond });
    out["verdict"] = json!(cal.verdict);
    // The breaths: every breath of each curve and every frame's breath and phase (a
    // phase's "cycle" above is its breath).
    let ph = &cal.phasing;
    out["breathing"] = json!({
        "phase": ph.rule,
        "breaths": { "1": ph.breaths[0], "2": ph.breaths[1] },
        "frames_unphased": { "1": ph.unphased[0], "2": ph.unphased[1] },
        "frames": ph.frames,
    });
    if let Some(u) = unc {
        out["uncertainty"] = json!({
            "noise": u.noise,
            "scatter": u.scatter,
            "markers": u.markers,
        });
    }
    if let Some(cc) = &cal.evaluation.cross_cycle {
        out["evaluation"]["cross_cycle"] = crtre(&Some(*cc));
    }
    if let Some(t) = &cal.truth {
        out["truth"] = json!(t);
    }
    if let Some(a) = &cal.backend.adapter {
        out["adapter"] = json!(a);
    }
    if let Some(f) = &cal.backend.fallback {
        out["backend_fallback"] = json!(f);
    }
    out
}

/// The verdict for people: its status, then each reason and hint on its own line.
pub fn verdict_lines(v: &crate::calibrate::verdict::Verdict) -> String {
    let mut s = format!(
        "verdict: {}{}\n",
        v.status.name(),
        match v.status {
            crate::calibrate::verdict::Status::Ok => " — nothing found against this calibration",
            crate::calibrate::verdict::Status::Check =>
                " — usable only once the reasons below are understood",
            crate::calibrate::verdict::Status::Fail => " — not usable",
        }
    );
    for r in &v.reasons {
        s.push_str(&format!("  because: {r}\n"));
    }
    for h in &v.hints {
        s.push_str(&format!("  hint: {h}\n"));
    }
    s
}

/// The `estimated` block (docs/formats.md): per parameter its value, 95 % interval and whether
/// the data identify it, with the fit's record.
pub fn estimated_json(e: &Estimated) -> Value {
    let param = |p: &ParamEstimate| {
        json!({
            "estimated": p.estimated,
            "value": p.value,
            "ci95": p.ci95,
            "identifiable": p.identifiable,
            "applied": p.is_applied(),
            "fitted": p.fitted,
            "std_error": p.std_error,
            "half_width": p.half_width,
            "resolution": p.resolution,
            "bounds": p.bounds,
            "reason": p.reason,
            "not_excluded95": p.not_excluded95,
            "midpoint": p.midpoint,
        })
    };
    json!({
        "mode": e.mode.name(),
        "offset_mm": param(&e.offset_mm),
        "lag_s": param(&e.lag_s),
        "applied": { "offset_mm": e.applied()[0], "lag_s": e.applied()[1] },
        "iterations": e.iterations,
        "converged": e.converged,
        "frames_used": e.frames_used,
        "phases_used": e.phases_used,
        "rms_before_mm": e.rms_before_mm,
        "rms_after_mm": e.rms_after_mm,
        "lag_scan": e.lag_scan,
        "lag_test": e.lag_test,
    })
}

/// One line per shared parameter, for people.
pub fn estimated_lines(e: &Estimated) -> String {
    let mut s = String::new();
    for (name, p, unit, scale) in [
        ("echo-to-centre offset", &e.offset_mm, "mm", 1.0),
        ("tracker–image lag", &e.lag_s, "ms", 1e3),
    ] {
        if !p.estimated {
            continue;
        }
        match (p.value, p.ci95) {
            (Some(v), Some([lo, hi])) => s.push_str(&format!(
                "estimated {name}: {:+.4} {unit} (95 % {:+.4} … {:+.4} {unit}), {}\n",
                v * scale,
                lo * scale,
                hi * scale,
                if p.is_applied() {
                    "applied"
                } else {
                    "consistent with none: not applied"
                }
            )),
            _ => s.push_str(&format!(
                "estimated {name}: not identified — {}\n",
                p.reason.as_deref().unwrap_or("no reason given")
            )),
        }
    }
    s
}

fn fmt3(x: f64) -> String {
    format!("{x:8.2}")
}

/// The paper's Table 3: per-marker calibrated vs physical positions (leave-one-phase-out
/// test positions averaged over phases) and their mean error.
pub fn table3(rows: &[MarkerRow], lopo: &Option<CrTre>) -> String {
    let mut s = String::new();
    s.push_str("Table 3 — dynamic calibration, per marker (leave-one-phase-out test positions, mean over phases)\n");
    s.push_str(
        " marker |      calibrated P_M (mm)   |       physical P_B (mm)    | mean |P_M−P_B| (mm)\n",
    );
    s.push_str("        |     x        y        z    |     x        y        z    |\n");
    for (k, r) in rows.iter().enumerate() {
        s.push_str(&format!(
            "   {:>2}   | {} {} {} | {} {} {} |   {:.3}\n",
            k + 1,
            fmt3(r.calibrated_mm[0]),
            fmt3(r.calibrated_mm[1]),
            fmt3(r.calibrated_mm[2]),
            fmt3(r.physical_mm[0]),
            fmt3(r.physical_mm[1]),
            fmt3(r.physical_mm[2]),
            r.mean_error_mm
        ));
    }
    if let Some(e) = lopo {
        s.push_str(&format!(
            "        CR {:.3} mm   TRE {:.3} mm   ({} test markers)\n",
            e.cr_mm, e.tre_mm, e.markers
        ));
    }
    s
}

/// One measured row of Table 4.
#[derive(Debug, Clone)]
pub struct Table4Row {
    pub method: String,
    pub source: String,
    pub cr_mm: Option<f64>,
    pub tre_mm: Option<f64>,
}

/// The paper's Table 4 figures, quoted (Guo et al. 2022, Table 4).
pub fn paper_table4() -> Vec<Table4Row> {
    let q = |m: &str, cr, tre| Table4Row {
        method: m.into(),
        source: "quoted: Guo et al. 2022, Table 4".into(),
        cr_mm: Some(cr),
        tre_mm: Some(tre),
    };
    vec![
        q("N-wire phantom (Carbajal et al. 2013)", 1.97, 2.06),
        q("Multi-wedge phantom (Najafi et al. 2014)", 1.58, 1.80),
        q(
            "4-D dynamic phantom (Guo et al., their experiment)",
            0.83,
            0.89,
        ),
    ]
}

pub fn table4(rows: &[Table4Row]) -> String {
    let w = rows
        .iter()
        .map(|r| r.method.len())
        .max()
        .unwrap_or(10)
        .max(6);
    let ws = rows
        .iter()
        .map(|r| r.source.len())
        .max()
        .unwrap_or(10)
        .max(6);
    let mut s = String::from("Table 4 — comparison of calibration methods\n");
    s.push_str(&format!(
        " {:<w$} | CR (mm) | TRE (mm) | {:<ws$}\n",
        "method", "where the numbers come from"
    ));
    let f = |x: Option<f64>| {
        x.map(|v| format!("{v:7.3}"))
            .unwrap_or_else(|| "    n/a".into())
    };
    for r in rows {
        s.push_str(&format!(
            " {:<w$} | {} | {}  | {:<ws$}\n",
            r.method,
            f(r.cr_mm),
            f(r.tre_mm),
            r.source
        ));
    }
    s
}

/// A short human summary of a calibration.
pub fn summary(cal: &Calibration) -> String {
    let mut s = String::new();
    let solved = cal.phases.iter().filter(|p| p.solution.is_some()).count();
    let mut stops: std::collections::BTreeMap<&str, usize> = Default::default();
    for p in &cal.phases {
        if let Some(sol) = &p.solution {
            *stops.entry(sol.stop.name()).or_default() += 1;
        }
    }
    s.push_str(&format!(
        "detector {}, fitness {}, rotation {}: {solved}/{} phases solved; swarm stops: {}\n",
        cal.config.detector.name(),
        cal.config.fitness.name(),
        cal.config.rotation.name(),
        cal.phases.len(),
        stops
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    ));
    let short: Vec<_> = cal.frames_short().collect();
    if !short.is_empty() {
        s.push_str(&format!(
            "{} frames with fewer markers than expected",
            short.len()
        ));
        let list: Vec<String> = short
            .iter()
            .take(8)
            .map(|f| {
                format!(
                    "s{} f{} ({}/{})",
                    f.sequence,
                    f.frame,
                    f.found(),
                    f.markers.len()
                )
            })
            .collect();
        s.push_str(&format!(
            ": {}{}\n",
            list.join(", "),
            if short.len() > 8 { ", …" } else { "" }
        ));
    }
    let e = &cal.evaluation;
    let ci =
        |v: Option<[f64; 2]>| v.map_or(String::new(), |[a, b]| format!(" (95 % {a:.3}–{b:.3})"));
    if let Some(l) = &e.leave_one_phase_out {
        s.push_str(&format!(
            "leave-one-phase-out: CR {:.3} mm{}, TRE {:.3} mm{}\n",
            l.cr_mm,
            ci(l.cr_ci95_mm),
            l.tre_mm,
            ci(l.tre_ci95_mm)
        ));
    }
    if let Some(c) = &e.cross_cycle {
        s.push_str(&format!(
            "cross-cycle:         CR {:.3} mm{}, TRE {:.3} mm{}\n",
            c.cr_mm,
            ci(c.cr_ci95_mm),
            c.tre_mm,
            ci(c.tre_ci95_mm)
        ));
    }
    if let Some(u) = &cal.uncertainty {
        if let Some((a, b)) = u.medians_deg() {
            s.push_str(&format!(
                "rotation uncertainty: 1σ median {a:.3}°, 95 % bound median {b:.3}°\n"
            ));
        }
    }
    if let Some(e) = &cal.estimated {
        s.push_str(&estimated_lines(e));
    }
    for w in &cal.warnings {
        s.push_str(&format!("warning: {w}\n"));
    }
    if let Some(t) = &cal.truth {
        s.push_str(&format!(
            "against truth: rotation error median {:.4}° (max {:.4}°), detection error {:.3} px RMS, recall {:.1}% ({}/{})\n",
            t.rotation_error_deg_median.unwrap_or(f64::NAN),
            t.rotation_error_deg_max.unwrap_or(f64::NAN),
            t.detection_error_px_rms.unwrap_or(f64::NAN),
            100.0 * t.recall,
            t.markers_recalled,
            t.markers_truth
        ));
        if t.markers_truth > 0 && t.recall < 0.5 {
            s.push_str(&format!(
                "warning: the {} detector found only {:.1}% of the balls the truth has: every figure above rests on the {} it found, not on the rig\n",
                cal.config.detector.name(),
                100.0 * t.recall,
                t.markers_recalled
            ));
        }
        if let Some(c) = t.rotation_ci95_coverage {
            s.push_str(&format!(
                "against truth: the truth rotation lies inside the phase's 95 % region in {:.1}% of phases{}\n",
                100.0 * c,
                t.rotation_ci95_coverage_residuals_only
                    .filter(|a| (a - c).abs() > 1e-12)
                    .map_or(String::new(), |a| format!(
                        " ({:.1}% with the regions of the residuals alone)",
                        100.0 * a
                    ))
            ));
        }
    }
    s
}

/// One row of `sonocal compare`: a method, what was measured, the value (mean, and the
/// standard deviation where the measure has one), and where the numbers come from.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CompareRow {
    pub method: String,
    pub metric: String,
    pub value_mm: Option<f64>,
    pub std_mm: Option<f64>,
    pub source: String,
}

/// The paper's Table 4 with measured rows beside the quoted ones.
pub fn compare_table(rows: &[CompareRow]) -> String {
    let w = |f: &dyn Fn(&CompareRow) -> usize| rows.iter().map(f).max().unwrap_or(6).max(6);
    let (wm, wk) = (
        w(&|r| r.method.chars().count()),
        w(&|r| r.metric.chars().count()),
    );
    let mut s = String::from("Table 4, measured — calibration methods side by side\n");
    s.push_str(&format!(
        " {:<wm$} | {:<wk$} |        mm       | where the numbers come from\n",
        "method", "measure"
    ));
    for r in rows {
        let v = match (r.value_mm, r.std_mm) {
            (Some(v), Some(sd)) => format!("{v:6.3} ± {sd:6.3}"),
            (Some(v), None) => format!("{v:6.3}         "),
            _ => "    n/a        ".to_string(),
        };
        s.push_str(&format!(
            " {:<wm$} | {:<wk$} | {v} | {}\n",
            r.method, r.metric, r.source
        ));
    }
    s
}

/// A 4×4 transform as an ITK transform file (`#Insight Transform File V1.0`, an
/// `AffineTransform_double_3_3`), which 3D Slicer and ITK read. ITK files hold the
/// resampling direction (from the fixed space to the moving one) in LPS, and Slicer
/// shows a loaded file as its inverse in RAS; so the file holds `F·T⁻¹·F` with
/// `F = diag(−1, −1, 1)`, and Slicer's linear transform ("to parent") is `T` itself, read
/// in the frames' own axes. `None` when `T` is not invertible.
pub fn itk_transform(t: &nalgebra::Matrix4<f64>) -> Option<String> {
    let f = lps_flip();
    let m = f * t.try_inverse()? * f;
    let mut p: Vec<String> = Vec::with_capacity(12);
    for r in 0..3 {
        for c in 0..3 {
            p.push(format!("{}", m[(r, c)]));
        }
    }
    for r in 0..3 {
        p.push(format!("{}", m[(r, 3)]));
    }
    Some(format!(
        "#Insight Transform File V1.0\n#Transform 0\nTransform: AffineTransform_double_3_3\nParameters: {}\nFixedParameters: 0 0 0\n",
        p.join(" ")
    ))
}

/// Reads back what [`itk_transform`] wrote: the transform `T`.
pub fn read_itk_transform(text: &str) -> Option<nalgebra::Matrix4<f64>> {
    if !text.starts_with("#Insight Transform File V1.0") {
        return None;
    }
    let line = text.lines().find_map(|l| l.strip_prefix("Parameters:"))?;
    let p: Vec<f64> = line
        .split_whitespace()
        .map(|x| x.parse().ok())
        .collect::<Option<_>>()?;
    if p.len() != 12 {
        return None;
    }
    let mut m = nalgebra::Matrix4::identity();
    for r in 0..3 {
        for c in 0..3 {
            m[(r, c)] = p[3 * r + c];
        }
        m[(r, 3)] = p[9 + r];
    }
    let f = lps_flip();
    (f * m * f).try_inverse()
}

/// `F = diag(−1, −1, 1)`: between ITK's LPS and Slicer's RAS (its own inverse).
fn lps_flip() -> nalgebra::Matrix4<f64> {
    nalgebra::Matrix4::from_diagonal(&nalgebra::Vector4::new(-1.0, -1.0, 1.0, 1.0))
}
