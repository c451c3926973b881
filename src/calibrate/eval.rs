//! Calibration reproducibility and target registration error (paper eq. 13–14)
//! under the two protocols, and the errors against ground truth.
//!
//! * **leave-one-phase-out**: phase t's rotation is predicted from its neighbours around
//!   the cycle (the nearest solved phase on each side, interpolated: slerp in `unit`
//!   mode, linear in the parameters in `paper` mode), and phase t's markers are the test;
//! * **cross-cycle**: the rotations solved on cycle 0 are applied to the same phases of
//!   every later cycle, whose markers are the test.
//!
//! [`evaluate`] runs both over a calibration's phases (with Table 3's per-marker rows);
//! [`evaluate_truth`] compares with a simulated dataset's ground truth.
//!
//! CR is the mean and TRE the root-mean-square of `|T·P_I − P_B|` over all test markers
//! of the protocol, pooled (per phase this is eq. 13 and eq. 14 exactly).

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use serde::Serialize;

use crate::geometry::{breast_rotation, RotationMode};

use crate::calibrate::config::RECALL_GATE_PX;
use crate::calibrate::frames::{observations, FrameMarkers, PhaseResult};
pub use crate::calibrate::stats::median;
use crate::calibrate::uncertainty::Uncertainty;
use crate::geometry::{describe_rotation, rotation_angle_between};
use crate::recording::Dataset;

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CrTre {
    pub cr_mm: f64,
    pub tre_mm: f64,
    /// Test markers pooled.
    pub markers: usize,
    /// Bootstrap 95 % intervals ([`bootstrap`]), when computed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cr_ci95_mm: Option<[f64; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tre_ci95_mm: Option<[f64; 2]>,
}

/// Bootstrap replicates of CR/TRE.
pub const BOOTSTRAP_REPLICATES: usize = 1000;
/// Consecutive phases per resampled block.
pub const BOOTSTRAP_BLOCK: usize = 5;

/// One test unit of a protocol: a phase's test errors, with its cycle and phase.
type Unit = (u32, u32, Vec<f64>);

/// CR/TRE with bootstrap 95 % intervals over phases and cycles: each cycle's phases are
/// resampled as a circular block bootstrap (blocks of [`BOOTSTRAP_BLOCK`] consecutive
/// phases, drawn with replacement; neighbouring phases share slow errors), the errors of
/// the drawn phases pooled, [`BOOTSTRAP_REPLICATES`] times; the intervals are the 2.5 and
/// 97.5 percentiles. Deterministic (a fixed stream).
pub fn bootstrap(units: &[Unit]) -> Option<CrTre> {
    let all: Vec<f64> = units.iter().flat_map(|u| u.2.iter().copied()).collect();
    let mut point = CrTre::from_errors(&all)?;
    let mut by_cycle: std::collections::BTreeMap<u32, Vec<&Unit>> = Default::default();
    for u in units {
        by_cycle.entry(u.0).or_default().push(u);
    }
    for v in by_cycle.values_mut() {
        v.sort_by_key(|u| u.1);
    }
    let mut rng = crate::rng::SplitMix64::new(0x5EED_B007);
    let (mut crs, mut tres) = (Vec::new(), Vec::new());
    for _ in 0..BOOTSTRAP_REPLICATES {
        let (mut sum, mut sq, mut n) = (0.0, 0.0, 0usize);
        for cyc in by_cycle.values() {
            let len = cyc.len();
            let blocks = len.div_ceil(BOOTSTRAP_BLOCK);
            for _ in 0..blocks {
                let start = (rng.uniform() * len as f64) as usize % len;
                for k in 0..BOOTSTRAP_BLOCK.min(len) {
                    for e in &cyc[(start + k) % len].2 {
                        sum += e;
                        sq += e * e;
                        n += 1;
                    }
                }
            }
        }
        if n > 0 {
            crs.push(sum / n as f64);
            tres.push((sq / n as f64).sqrt());
        }
    }
    let pct = |v: &mut Vec<f64>| -> Option<[f64; 2]> {
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
        Some([at(0.025), at(0.975)])
    };
    point.cr_ci95_mm = pct(&mut crs);
    point.tre_ci95_mm = pct(&mut tres);
    Some(point)
}

impl CrTre {
    pub fn from_errors(errors: &[f64]) -> Option<CrTre> {
        if errors.is_empty() {
            return None;
        }
        let n = errors.len() as f64;
        Some(CrTre {
            cr_mm: errors.iter().sum::<f64>() / n,
            tre_mm: (errors.iter().map(|e| e * e).sum::<f64>() / n).sqrt(),
            markers: errors.len(),
            cr_ci95_mm: None,
            tre_ci95_mm: None,
        })
    }
}

/// Interpolates a rotation block between two solved phases at fraction `s` from `a`.
pub fn interpolate_rotation(mode: RotationMode, a: &[f64], b: &[f64], s: f64) -> Matrix3<f64> {
    match mode {
        RotationMode::Unit => {
            let qa = UnitQuaternion::from_scaled_axis(Vector3::new(a[0], a[1], a[2]));
            let qb = UnitQuaternion::from_scaled_axis(Vector3::new(b[0], b[1], b[2]));
            let q = qa.try_slerp(&qb, s, 1e-12).unwrap_or(qa);
            *q.to_rotation_matrix().matrix()
        }
        RotationMode::Paper => {
            let p: Vec<f64> = a.iter().zip(b).map(|(x, y)| x + s * (y - x)).collect();
            breast_rotation(mode, &p)
        }
    }
}

/// Leave-one-phase-out prediction for phase `t` of a cycle whose solved parameters are
/// `params[phase]` (`None` where unsolved): the nearest solved phase on each side,
/// cyclically. `None` when fewer than two other phases are solved.
pub fn predict_left_out(
    mode: RotationMode,
    params: &[Option<Vec<f64>>],
    t: usize,
) -> Option<Matrix3<f64>> {
    let n = params.len();
    if n < 3 {
        return None;
    }
    let mut before = None;
    let mut after = None;
    for k in 1..n {
        if before.is_none() {
            if let Some(p) = &params[(t + n - k) % n] {
                before = Some((k, p));
            }
        }
        if after.is_none() {
            if let Some(p) = &params[(t + k) % n] {
                after = Some((k, p));
            }
        }
    }
    let ((kb, pb), (ka, pa)) = (before?, after?);
    if kb + ka > n {
        // Both sides found the same single phase.
        return None;
    }
    Some(interpolate_rotation(
        mode,
        pb,
        pa,
        kb as f64 / (kb + ka) as f64,
    ))
}

/// Per-marker statistics of the leave-one-phase-out test (the paper's Table 3).
#[derive(Debug, Clone, Serialize)]
pub struct MarkerRow {
    pub curve: u8,
    pub index: u8,
    pub calibrated_mm: [f64; 3],
    pub physical_mm: [f64; 3],
    pub mean_error_mm: f64,
    /// Standard deviation of the errors (sample; 0 for a single test).
    pub std_error_mm: f64,
    pub tests: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct Evaluation {
    pub leave_one_phase_out: Option<CrTre>,
    pub cross_cycle: Option<CrTre>,
    pub markers: Vec<MarkerRow>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TruthEvaluation {
    pub rotation_error_deg_median: Option<f64>,
    pub rotation_error_deg_max: Option<f64>,
    pub rotation_error_deg: Vec<f64>,
    pub detection_error_px_rms: Option<f64>,
    /// Mean axial (v) and lateral (u) detection error of the recalled markers, px.
    pub detection_bias_px: Option<[f64; 2]>,
    pub recall: f64,
    pub markers_truth: usize,
    pub markers_recalled: usize,
    /// Share of solved phases whose truth rotation lies inside their 95 % region (when
    /// the calibration has per-phase uncertainties).
    pub rotation_ci95_coverage: Option<f64>,
    /// The same with the regions from the residuals alone (without the phases' scatter's
    /// extra covariance, [`crate::calibrate::uncertainty::PhaseScatter`]).
    pub rotation_ci95_coverage_residuals_only: Option<f64>,
}

/// Marker errors `|T·P_I − P_B|` of one phase's frames under a rotation block.
fn test_errors(
    ds: &Dataset,
    frames: &[FrameMarkers],
    idx: [Option<usize>; 2],
    r: &nalgebra::Matrix3<f64>,
    mut each: impl FnMut(u8, u8, Vector3<f64>, f64),
) {
    for obs in observations(ds, frames, idx) {
        let t0 = Vector3::from(ds.meta.bracket_to_breast_translation_mm);
        let p = r * obs.q + t0;
        let err = (p - (obs.b + t0)).norm();
        each(obs.curve, obs.index, p, err);
    }
}

/// Both protocols' CR/TRE with Table 3's per-marker rows (no intervals: the live engine's
/// per-cycle evaluation; see [`evaluate_with_intervals`]).
pub fn evaluate(
    ds: &Dataset,
    frames: &[FrameMarkers],
    phases: &[PhaseResult],
    mode: RotationMode,
) -> Evaluation {
    evaluation(ds, frames, phases, mode, false)
}

/// [`evaluate`] with bootstrap 95 % intervals on CR and TRE ([`bootstrap`]).
pub fn evaluate_with_intervals(
    ds: &Dataset,
    frames: &[FrameMarkers],
    phases: &[PhaseResult],
    mode: RotationMode,
) -> Evaluation {
    evaluation(ds, frames, phases, mode, true)
}

fn evaluation(
    ds: &Dataset,
    frames: &[FrameMarkers],
    phases: &[PhaseResult],
    mode: RotationMode,
    intervals: bool,
) -> Evaluation {
    let fpc = ds.meta.frames_per_cycle as usize;
    // Per cycle present: solved parameters and results by phase.
    type Cycle<'a> = (Vec<Option<Vec<f64>>>, Vec<Option<&'a PhaseResult>>);
    let mut cycles: std::collections::BTreeMap<u32, Cycle<'_>> = Default::default();
    for p in phases {
        let c = cycles
            .entry(p.cycle)
            .or_insert_with(|| (vec![None; fpc], vec![None; fpc]));
        c.0[p.phase as usize] = p.solution.as_ref().map(|s| s.params.clone());
        c.1[p.phase as usize] = Some(p);
    }
    let mut lopo: Vec<Unit> = Vec::new();
    // Per marker: summed calibrated position, error, squared error, count.
    type Acc = (Vector3<f64>, f64, f64, usize);
    let mut rows: std::collections::BTreeMap<(u8, u8), Acc> = Default::default();
    for (params, index) in cycles.values() {
        for t in 0..fpc {
            let Some(p) = index[t] else { continue };
            let Some(r) = predict_left_out(mode, params, t) else {
                continue;
            };
            let mut unit = Vec::new();
            test_errors(ds, frames, p.frames, &r, |curve, i, pos, e| {
                unit.push(e);
                let row = rows
                    .entry((curve, i))
                    .or_insert((Vector3::zeros(), 0.0, 0.0, 0));
                row.0 += pos;
                row.1 += e;
                row.2 += e * e;
                row.3 += 1;
            });
            lopo.push((p.cycle, p.phase, unit));
        }
    }
    // Trained on the first cycle, tested on every later one.
    let mut cross: Vec<Unit> = Vec::new();
    let mut it = cycles.values();
    if let Some((train, _)) = it.next() {
        for (_, index) in it {
            for t in 0..fpc {
                let (Some(p), Some(trained)) = (index[t], &train[t]) else {
                    continue;
                };
                let r = breast_rotation(mode, trained);
                let mut unit = Vec::new();
                test_errors(ds, frames, p.frames, &r, |_, _, _, e| unit.push(e));
                cross.push((p.cycle, p.phase, unit));
            }
        }
    }
    let markers = rows
        .into_iter()
        .map(|((curve, index), (sum, err, err2, n))| {
            let mean = err / n as f64;
            let var = if n > 1 {
                ((err2 - n as f64 * mean * mean) / (n as f64 - 1.0)).max(0.0)
            } else {
                0.0
            };
            MarkerRow {
                curve,
                index,
                calibrated_mm: (sum / n as f64).into(),
                physical_mm: ds.meta.markers(curve)[index as usize],
                mean_error_mm: mean,
                std_error_mm: var.sqrt(),
                tests: n,
            }
        })
        .collect();
    let crtre = |units: &[Unit]| {
        if intervals {
            bootstrap(units)
        } else {
            let all: Vec<f64> = units.iter().flat_map(|u| u.2.iter().copied()).collect();
            CrTre::from_errors(&all)
        }
    };
    Evaluation {
        leave_one_phase_out: crtre(&lopo),
        cross_cycle: crtre(&cross),
        markers,
    }
}

/// A phase's true rotation vector: with every frame's rotation in the truth (irregular
/// breaths), the mean of its frames' (they are near one breath state, not at one); else the
/// truth's rotation for its cycle and phase.
pub fn truth_rotation(
    truth: &crate::recording::Truth,
    frames: &[FrameMarkers],
    p: &PhaseResult,
) -> Option<[f64; 3]> {
    if truth.frame_rotations.is_empty() {
        return truth.rotation(p.cycle, p.phase);
    }
    let rvs: Vec<Vector3<f64>> = p
        .frames
        .iter()
        .flatten()
        .filter_map(|&i| frames.get(i))
        .filter_map(|f| truth.frame_rotation(f.sequence, f.frame))
        .map(Vector3::from)
        .collect();
    if rvs.is_empty() {
        return None;
    }
    let mean = rvs.iter().sum::<Vector3<f64>>() / rvs.len() as f64;
    Some(mean.into())
}

pub fn evaluate_truth(
    ds: &Dataset,
    frames: &[FrameMarkers],
    phases: &[PhaseResult],
    mode: RotationMode,
    uncertainty: Option<&Uncertainty>,
) -> Option<TruthEvaluation> {
    let truth = ds.truth.as_ref()?;
    let mut rot = Vec::new();
    let (mut inside, mut judged) = (0usize, 0usize);
    let (mut inside_alone, mut judged_alone) = (0usize, 0usize);
    let extra = uncertainty
        .and_then(|u| u.scatter.as_ref())
        .map(|s| nalgebra::Matrix3::from_row_slice(&s.extra_cov_rad2));
    for (k, p) in phases.iter().enumerate() {
        let (Some(s), Some(rv)) = (&p.solution, truth_rotation(truth, frames, p)) else {
            continue;
        };
        let (_, _, solved_rv) = describe_rotation(mode, &s.params);
        let solved = breast_rotation(RotationMode::Unit, &solved_rv);
        let t = breast_rotation(RotationMode::Unit, &rv);
        rot.push(rotation_angle_between(&solved, &t).to_degrees());
        let region = uncertainty
            .and_then(|u| u.phases.get(k))
            .and_then(|x| x.as_ref());
        if let Some(c) = region.and_then(|r| r.contains(&solved, &t)) {
            judged += 1;
            inside += c as usize;
        }
        let alone = region.and_then(|r| {
            let c = nalgebra::Matrix3::from_row_slice(&r.rotation_cov_rad2);
            crate::calibrate::uncertainty::inside(&(c - extra.unwrap_or_default()), &solved, &t)
        });
        if let Some(c) = alone {
            judged_alone += 1;
            inside_alone += c as usize;
        }
    }
    let (mut n_truth, mut n_found, mut sq) = (0usize, 0usize, 0.0f64);
    let (mut su, mut sv) = (0.0f64, 0.0f64);
    for f in frames {
        let Some(tm) = truth.markers(f.sequence, f.frame) else {
            continue;
        };
        for (i, t) in tm.iter().enumerate() {
            n_truth += 1;
            if let Some(Some(m)) = f.markers.get(i) {
                let d2 = (m[0] - t[0]).powi(2) + (m[1] - t[1]).powi(2);
                if d2.sqrt() <= RECALL_GATE_PX {
                    n_found += 1;
                    sq += d2;
                    su += m[0] - t[0];
                    sv += m[1] - t[1];
                }
            }
        }
    }
    Some(TruthEvaluation {
        rotation_error_deg_median: median(&rot),
        rotation_error_deg_max: rot.iter().copied().reduce(f64::max),
        rotation_error_deg: rot,
        detection_error_px_rms: (n_found > 0).then(|| (sq / n_found as f64).sqrt()),
        detection_bias_px: (n_found > 0).then(|| [sv / n_found as f64, su / n_found as f64]),
        recall: if n_truth > 0 {
            n_found as f64 / n_truth as f64
        } else {
            0.0
        },
        markers_truth: n_truth,
        markers_recalled: n_found,
        rotation_ci95_coverage: (judged > 0).then(|| inside as f64 / judged as f64),
        rotation_ci95_coverage_residuals_only: (judged_alone > 0)
            .then(|| inside_alone as f64 / judged_alone as f64),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cr_tre_of_known_errors() {
        let e = CrTre::from_errors(&[3.0, 4.0]).unwrap();
        assert!((e.cr_mm - 3.5).abs() < 1e-12);
        assert!((e.tre_mm - (12.5f64).sqrt()).abs() < 1e-12);
        assert!(CrTre::from_errors(&[]).is_none());
    }

    #[test]
    fn left_out_phase_is_midway_between_neighbours() {
        let params: Vec<Option<Vec<f64>>> = (0..10)
            .map(|i| Some(vec![0.01 * i as f64, 0.0, 0.0]))
            .collect();
        let r = predict_left_out(RotationMode::Unit, &params, 5).unwrap();
        let expect = breast_rotation(RotationMode::Unit, &[0.05, 0.0, 0.0]);
        assert!((r - expect).norm() < 1e-12);
        // Wraps around the cycle, and skips an unsolved neighbour.
        let mut p2 = params.clone();
        p2[1] = None;
        let r0 = predict_left_out(RotationMode::Unit, &p2, 0).unwrap();
        let expect0 = interpolate_rotation(
            RotationMode::Unit,
            &[0.09, 0.0, 0.0],
            &[0.02, 0.0, 0.0],
            1.0 / 3.0,
        );
        assert!((r0 - expect0).norm() < 1e-12);
    }

    #[test]
    fn median_even_and_odd() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), Some(2.5));
    }
}
