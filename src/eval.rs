//! Calibration reproducibility and target registration error (SPEC §6, paper eq. 13–14)
//! under the two protocols, and the errors against ground truth.
//!
//! * **leave-one-phase-out**: phase t's rotation is predicted from its neighbours around
//!   the cycle (the nearest solved phase on each side, interpolated: slerp in `unit`
//!   mode, linear in the parameters in `paper` mode), and phase t's markers are the test;
//! * **cross-cycle**: the rotations solved on cycle 0 are applied to the same phases of
//!   every later cycle, whose markers are the test.
//!
//! CR is the mean and TRE the root-mean-square of `|T·P_I − P_B|` over all test markers
//! of the protocol, pooled (per phase this is eq. 13 and eq. 14 exactly).

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use serde::Serialize;

use crate::geometry::{breast_rotation, RotationMode};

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
