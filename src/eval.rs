//! Calibration reproducibility and target registration error (SPEC §6, paper eq. 13–14)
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

use crate::calibrate::{observations, FrameMarkers, PhaseResult, RECALL_GATE_PX};
use crate::dataset::Dataset;
use crate::geometry::{describe_rotation, rotation_angle_between};

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CrTre {
    pub cr_mm: f64,
    pub tre_mm: f64,
    /// Test markers pooled.
    pub markers: usize,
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

/// Median of a list (mean of the middle two for even lengths).
pub fn median(values: &[f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let m = v.len() / 2;
    Some(if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    })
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
    pub recall: f64,
    pub markers_truth: usize,
    pub markers_recalled: usize,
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

pub fn evaluate(
    ds: &Dataset,
    frames: &[FrameMarkers],
    phases: &[PhaseResult],
    mode: RotationMode,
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
    let mut lopo = Vec::new();
    // Per marker: summed calibrated position, error, squared error, count.
    type Acc = (Vector3<f64>, f64, f64, usize);
    let mut rows: std::collections::BTreeMap<(u8, u8), Acc> = Default::default();
    for (params, index) in cycles.values() {
        for t in 0..fpc {
            let Some(p) = index[t] else { continue };
            let Some(r) = predict_left_out(mode, params, t) else {
                continue;
            };
            test_errors(ds, frames, p.frames, &r, |curve, i, pos, e| {
                lopo.push(e);
                let row = rows
                    .entry((curve, i))
                    .or_insert((Vector3::zeros(), 0.0, 0.0, 0));
                row.0 += pos;
                row.1 += e;
                row.2 += e * e;
                row.3 += 1;
            });
        }
    }
    // Trained on the first cycle, tested on every later one.
    let mut cross = Vec::new();
    let mut it = cycles.values();
    if let Some((train, _)) = it.next() {
        for (_, index) in it {
            for t in 0..fpc {
                let (Some(p), Some(trained)) = (index[t], &train[t]) else {
                    continue;
                };
                let r = breast_rotation(mode, trained);
                test_errors(ds, frames, p.frames, &r, |_, _, _, e| cross.push(e));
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
    Evaluation {
        leave_one_phase_out: CrTre::from_errors(&lopo),
        cross_cycle: CrTre::from_errors(&cross),
        markers,
    }
}

pub fn evaluate_truth(
    ds: &Dataset,
    frames: &[FrameMarkers],
    phases: &[PhaseResult],
    mode: RotationMode,
) -> Option<TruthEvaluation> {
    let truth = ds.truth.as_ref()?;
    let mut rot = Vec::new();
    for p in phases {
        let (Some(s), Some(rv)) = (&p.solution, truth.rotation(p.cycle, p.phase)) else {
            continue;
        };
        let (_, _, solved_rv) = describe_rotation(mode, &s.params);
        let solved = breast_rotation(RotationMode::Unit, &solved_rv);
        let t = breast_rotation(RotationMode::Unit, &rv);
        rot.push(rotation_angle_between(&solved, &t).to_degrees());
    }
    let (mut n_truth, mut n_found, mut sq) = (0usize, 0usize, 0.0f64);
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
                }
            }
        }
    }
    Some(TruthEvaluation {
        rotation_error_deg_median: median(&rot),
        rotation_error_deg_max: rot.iter().copied().reduce(f64::max),
        rotation_error_deg: rot,
        detection_error_px_rms: (n_found > 0).then(|| (sq / n_found as f64).sqrt()),
        recall: if n_truth > 0 {
            n_found as f64 / n_truth as f64
        } else {
            0.0
        },
        markers_truth: n_truth,
        markers_recalled: n_found,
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
