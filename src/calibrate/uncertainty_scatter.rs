//! The phases' scatter against their claimed regions ([`super`], docs/estimation.md "What
//! a phase's residuals cannot see"): the self-check that needs no truth, and the extra
//! covariance it finds.

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

use super::PhaseUncertainty;
use crate::calibrate::frames::PhaseResult;
use crate::geometry::{breast_rotation, describe_rotation, rotation_vector, RotationMode};

/// The phases' scatter against their claimed covariance (docs/estimation.md, "What a
/// phase's residuals cannot see"): over every three consecutive solved phases of a
/// breath, the second difference of their rotations, `d = log(R₊Rᵀ) − log(R R₋ᵀ)`,
/// holds each phase's error (`e₊ − 2e + e₋`) and a breath's curvature (0.015° for 3° at
/// 90 phases a breath, against errors of tenths of a degree). Each `d` whitened by its
/// claimed `C₊ + 4C + C₋`, their mean outer product's largest eigenvalue is the
/// self-check; what the mean `d dᵀ` exceeds the mean claim by, a sixth
/// of it made positive semi-definite, is noise common to a phase's frames that the
/// phase's rotation absorbed (the tracker's orientation error of a frame turns all its
/// markers at once), added to every phase's covariance.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PhaseScatter {
    /// Second differences used.
    pub triples: usize,
    /// The second differences against their claimed covariances, in the claims' own
    /// metric, along the direction where they exceed them most (√ of the largest
    /// eigenvalue of the mean whitened `d dᵀ`): 1 when the residuals' regions are right,
    /// above when they claim too little along some axis.
    pub ratio: f64,
    /// The same with the extra covariance carried.
    pub ratio_after: f64,
    /// The extra covariance (rad², row-major, the left error rotation's vector) and its
    /// RMS angle (degrees, √trace).
    pub extra_cov_rad2: [f64; 9],
    pub extra_sigma_deg: f64,
}

/// Second differences needed for the self-check.
pub const SCATTER_MIN_TRIPLES: usize = 20;
/// Phases a breath at least: fewer, and a breath's own curvature is in the differences.
pub const SCATTER_MIN_PHASES: u32 = 30;
/// The self-check warns beyond this ratio either way.
pub const SCATTER_WARN: f64 = 1.5;

/// [`PhaseScatter`] over the solved phases with a region; `None` with fewer than
/// [`SCATTER_MIN_TRIPLES`] triples or [`SCATTER_MIN_PHASES`] phases a breath.
pub(super) fn phase_scatter(
    phases: &[PhaseResult],
    regions: &[Option<PhaseUncertainty>],
    mode: RotationMode,
    frames_per_cycle: u32,
) -> Option<PhaseScatter> {
    if frames_per_cycle < SCATTER_MIN_PHASES {
        return None;
    }
    let mut at: std::collections::BTreeMap<(u32, u32), (Matrix3<f64>, Matrix3<f64>)> =
        Default::default();
    for (p, r) in phases.iter().zip(regions) {
        if let (Some(s), Some(r)) = (&p.solution, r) {
            let (_, _, rv) = describe_rotation(mode, &s.params);
            let rot = breast_rotation(RotationMode::Unit, &rv);
            at.insert(
                (p.cycle, p.phase),
                (rot, Matrix3::from_row_slice(&r.rotation_cov_rad2)),
            );
        }
    }
    // Each triple's second difference and its claimed covariance C₊ + 4C + C₋.
    let mut triples: Vec<(Vector3<f64>, Matrix3<f64>)> = Vec::new();
    for (&(c, k), (r, cov)) in &at {
        let (Some(k0), Some((r1, c1))) = (k.checked_sub(1), at.get(&(c, k + 1))) else {
            continue;
        };
        let Some((r0, c0)) = at.get(&(c, k0)) else {
            continue;
        };
        let d = rotation_vector(&(r1 * r.transpose())) - rotation_vector(&(r * r0.transpose()));
        triples.push((d, c1 + cov * 4.0 + c0));
    }
    let n = triples.len();
    let claimed = triples.iter().map(|t| t.1).sum::<Matrix3<f64>>() / n.max(1) as f64;
    if n < SCATTER_MIN_TRIPLES || claimed.trace() <= 0.0 {
        return None;
    }
    let dd = triples
        .iter()
        .map(|(d, _)| d * d.transpose())
        .sum::<Matrix3<f64>>()
        / n as f64;
    let excess = (dd - claimed) / 6.0;
    let e = excess.symmetric_eigen();
    let clipped = e.eigenvalues.map(|v| v.max(0.0));
    let extra = e.eigenvectors * Matrix3::from_diagonal(&clipped) * e.eigenvectors.transpose();
    let ratio = whitened_ratio(&triples, Matrix3::zeros())?;
    let ratio_after = whitened_ratio(&triples, extra * 6.0)?;
    Some(PhaseScatter {
        triples: n,
        ratio,
        ratio_after,
        extra_cov_rad2: std::array::from_fn(|k| extra[(k / 3, k % 3)]),
        extra_sigma_deg: extra.trace().max(0.0).sqrt().to_degrees(),
    })
}

/// √ of the largest eigenvalue of the mean of `L⁻¹ d dᵀ L⁻ᵀ` over the triples, `L L ᵀ`
/// each one's claimed covariance plus `add`: 1 when the claims are right in every
/// direction, above when the phases scatter more than claimed along some direction — a
/// region thin along one axis is judged along that axis, not by the trace its widest
/// axes make. Triples whose claim is not positive definite are left out; `None` with
/// fewer than [`SCATTER_MIN_TRIPLES`] left.
fn whitened_ratio(triples: &[(Vector3<f64>, Matrix3<f64>)], add: Matrix3<f64>) -> Option<f64> {
    let (mut m, mut n) = (Matrix3::zeros(), 0usize);
    for (d, claim) in triples {
        let Some(w) = (claim + add)
            .cholesky()
            .and_then(|l| l.l().solve_lower_triangular(d))
        else {
            continue;
        };
        m += w * w.transpose();
        n += 1;
    }
    if n < SCATTER_MIN_TRIPLES {
        return None;
    }
    let m = m / n as f64;
    let top = m
        .symmetric_eigenvalues()
        .iter()
        .copied()
        .fold(0.0f64, f64::max);
    top.is_finite().then(|| top.sqrt())
}

/// The self-check's warning, when the phases scatter more than 1.5× more than their
/// regions claim along some direction, or 1.5× less along every one.
pub(super) fn scatter_warning(sc: &PhaseScatter) -> Option<String> {
    if sc.ratio > SCATTER_WARN {
        Some(format!(
            "the phases' rotations scatter {:.2}× more from one phase to the next than their residuals claim, along the regions' worst direction ({} triples): the regions carry the extra {:.3}° RMS, noise common to a phase's frames (the tracker's orientation, a frame's timing) that its rotation absorbed",
            sc.ratio, sc.triples, sc.extra_sigma_deg
        ))
    } else if sc.ratio < 1.0 / SCATTER_WARN {
        Some(format!(
            "the phases' rotations scatter {:.2}× less from one phase to the next than their residuals claim, in every direction ({} triples): their errors move together from phase to phase (a bias, a lag), or the regions are wider than the errors",
            sc.ratio, sc.triples
        ))
    } else {
        None
    }
}
