//! The fit behind [`super::estimate`]: the instrumental-variables Newton iteration over
//! a [`Problem`] with its robust covariance, and each phase's sensitivity to the shared
//! parameters.

use nalgebra::{DMatrix, DVector};

use super::problem::{Lin, Problem, Trajectory};
use super::*;
use crate::calibrate::stats::t975;
use crate::solve::fitness::residuals;

/// The result of one fit.
#[derive(Debug, Clone)]
pub struct Fit {
    pub s: [f64; 2],
    /// Which parameters were fitted (the covariance's rows, offset first).
    pub active: [bool; 2],
    /// Per phase of the problem, its fitted parameters (`None`: left out of the fit).
    pub params: Vec<Option<Vec<f64>>>,
    /// Covariance of the active parameters (offset first), robust, and its clusters.
    pub cov: Option<DMatrix<f64>>,
    pub clusters: usize,
    pub iterations: usize,
    pub converged: bool,
    pub at_bound: [bool; 2],
    pub rms_before: f64,
    pub rms_after: f64,
    pub phases_used: usize,
    pub frames_used: usize,
}

/// The search bounds: the offset's, and the lag's ±[`LAG_BOUND_S`] about the problem's
/// centre, within the wide scan's ±[`WIDE_LAG_S`].
pub(super) fn bounds(problem: &Problem<'_>) -> [[f64; 2]; 2] {
    let r = OFFSET_BOUND_RADII * problem.meta.ball_radius_mm;
    let c = problem.lag_centre;
    [
        [-r, r],
        [
            (c - LAG_BOUND_S).max(-WIDE_LAG_S),
            (c + LAG_BOUND_S).min(WIDE_LAG_S),
        ],
    ]
}

/// Fits the `active` shared parameters (0 offset, 1 lag) from `(0, 0)`.
pub fn fit(problem: &Problem<'_>, active: [bool; 2]) -> Fit {
    let act: Vec<usize> = (0..2).filter(|&a| active[a]).collect();
    let usable = &problem.usable;
    // Phases on usable frames only, so that every residual vector keeps its length.
    let mut index = Vec::new();
    let mut phases: Vec<PhaseInput> = Vec::new();
    for (i, p) in problem.phases.iter().enumerate() {
        let frames = p.frames.map(|f| f.filter(|&i| usable[i]));
        if frames.iter().any(Option::is_some) {
            index.push(i);
            phases.push(PhaseInput {
                frames,
                params: p.params.clone(),
            });
        }
    }
    let frames_used = usable.iter().filter(|&&u| u).count();
    let bnd = bounds(problem);
    // The lag from its centre (0 unless the wide scan moved it); the offset from 0.
    let mut s = [0.0, if active[1] { problem.lag_centre } else { 0.0 }];
    let (c0, n0) = problem.cost(
        &phases,
        &problem.points_at(s, usable, Trajectory::Interpolated),
    );
    let rms_before = (c0 / n0.max(1) as f64).sqrt();
    let mut iterations = 0;
    let mut converged = act.is_empty();
    let mut at_bound = [false; 2];
    let k = act.len();
    let mut cov = None;
    let mut clusters = 0;
    let mut damping = 1.0;
    let mut last_step: Option<DVector<f64>> = None;
    loop {
        let sets = problem.point_sets(s, &act, usable);
        let lins: Vec<Option<Lin>> = crate::par::map(&phases, |p| problem.linearise(p, &sets));
        let mut m = DMatrix::<f64>::zeros(k, k);
        let mut g = DVector::<f64>::zeros(k);
        let mut meat = DMatrix::<f64>::zeros(k, k);
        let mut gc = DVector::<f64>::zeros(k);
        let (mut in_cluster, mut nc) = (0, 0);
        for l in lins.iter().flatten() {
            let (xt, zt) = l.reduced();
            m += zt.transpose() * &xt;
            let gp = zt.transpose() * &l.r;
            g += &gp;
            gc += gp;
            in_cluster += 1;
            if in_cluster == CLUSTER_PHASES {
                meat += &gc * gc.transpose();
                gc.fill(0.0);
                in_cluster = 0;
                nc += 1;
            }
        }
        if in_cluster > 0 {
            meat += &gc * gc.transpose();
            nc += 1;
        }
        let minv = (k > 0).then(|| m.clone().try_inverse()).flatten();
        // Hopeless: near its fixed point (the last step well inside its interval) a
        // parameter whose interval is still over twice its resolution cannot come out
        // identified; the fit stops there.
        let hopeless = match (&minv, &last_step) {
            (Some(mi), Some(prev)) if iterations >= 2 && nc >= 2 => {
                let c = mi * &meat * mi.transpose() * (nc as f64 / (nc as f64 - 1.0));
                let q = t975(nc - 1);
                act.iter().enumerate().any(|(i, &ai)| {
                    let hw = q * c[(i, i)].max(0.0).sqrt();
                    let res = if ai == 0 {
                        OFFSET_RESOLUTION_MM
                    } else {
                        LAG_RESOLUTION_FRAMES / problem.meta.fps
                    };
                    hw > 2.0 * res && prev[i].abs() < 0.25 * hw
                })
            }
            _ => false,
        };
        if converged || hopeless || iterations >= MAX_ITERATIONS || minv.is_none() {
            // The covariance at the point reached.
            if let (Some(mi), true) = (minv, nc >= 2) {
                let scale = nc as f64 / (nc as f64 - 1.0);
                cov = Some(&mi * meat * mi.transpose() * scale);
                clusters = nc;
            }
            break;
        }
        let Some(mi) = minv else { break };
        iterations += 1;
        let mut step = -(&mi * &g);
        // A trust region: a step along a nearly flat direction is cut to size.
        let limits: Vec<f64> = act
            .iter()
            .map(|&ai| {
                if ai == 0 {
                    MAX_STEP_RADII * problem.meta.ball_radius_mm
                } else {
                    MAX_STEP_LAG_S
                }
            })
            .collect();
        let over = (0..k)
            .map(|c| step[c].abs() / limits[c])
            .fold(1.0f64, f64::max);
        step /= over;
        // The score is piecewise smooth (an interpolation's slope changes at each tracker
        // sample): a step that turns back is halved, and so are the later ones.
        if let Some(prev) = &last_step {
            if step.dot(prev) < 0.0 {
                damping *= 0.5;
            }
        }
        step *= damping;
        last_step = Some(step.clone());
        let mut next = s;
        for (c, &ai) in act.iter().enumerate() {
            let v = s[ai] + step[c];
            next[ai] = v.clamp(bnd[ai][0], bnd[ai][1]);
            at_bound[ai] = next[ai] != v;
        }
        let ds = DVector::from_iterator(k, act.iter().map(|&ai| next[ai] - s[ai]));
        // Variable projection: each phase's rotation follows the linear prediction, then
        // is refined at the new point by the solver's own least squares (a prediction
        // through a poorly conditioned phase cannot run away).
        let moved = problem.points_at(next, usable, Trajectory::Interpolated);
        let updated: Vec<Vec<f64>> =
            crate::par::map(&phases.iter().zip(&lins).collect::<Vec<_>>(), |(p, l)| {
                let mut start = p.params.clone();
                if let Some(l) = l {
                    let dth = -(&l.pinv * (&l.r + &l.x * &ds));
                    for (x, d) in start.iter_mut().zip(dth.iter().take(l.dims)) {
                        *x += d;
                    }
                }
                let obs = problem.observations(p, &moved);
                let cost = |q: &[f64]| {
                    let mut r = Vec::new();
                    residuals(problem.rotation, problem.fitness, q, &obs, &mut r);
                    r.iter().map(|e| e * e).sum::<f64>()
                };
                // From the prediction or, if that is worse, from where the phase was.
                let from = if cost(&start) <= cost(&p.params) {
                    start
                } else {
                    p.params.clone()
                };
                crate::solve::refine::refine(problem.rotation, problem.fitness, &from, &obs).params
            });
        for (p, q) in phases.iter_mut().zip(updated) {
            p.params = q;
        }
        // Converged at a thousandth of what would identify each parameter.
        let small = act.iter().all(|&ai| {
            let tol = 1e-3
                * if ai == 0 {
                    OFFSET_RESOLUTION_MM
                } else {
                    LAG_RESOLUTION_FRAMES / problem.meta.fps
                };
            (next[ai] - s[ai]).abs() < tol
        });
        s = next;
        if small || at_bound.iter().any(|&b| b) {
            converged = small;
            if !small {
                // Stuck at a bound: one more linearisation gives its covariance.
                converged = true;
            }
        }
    }
    let (c1, n1) = problem.cost(
        &phases,
        &problem.points_at(s, usable, Trajectory::Interpolated),
    );
    let mut params = vec![None; problem.phases.len()];
    for (&i, p) in index.iter().zip(&phases) {
        params[i] = Some(p.params.clone());
    }
    Fit {
        s,
        active,
        params,
        cov,
        clusters,
        iterations,
        converged: converged && !at_bound.iter().any(|&b| b),
        at_bound,
        rms_before,
        rms_after: (c1 / n1.max(1) as f64).sqrt(),
        phases_used: phases.len(),
        frames_used,
    }
}

/// Per phase of the problem (its `params` as they are now), how its parameters move
/// with the `active` shared ones at `s`: `∂θ/∂s = −(JᵀJ)⁻¹Jᵀ Z`, with the lag's
/// instrument for its derivative; `None` for a phase without every frame usable.
pub fn sensitivities(
    problem: &Problem<'_>,
    s: [f64; 2],
    active: [bool; 2],
) -> Vec<Option<DMatrix<f64>>> {
    let act: Vec<usize> = (0..2).filter(|&a| active[a]).collect();
    if act.is_empty() {
        return vec![None; problem.phases.len()];
    }
    let usable = &problem.usable;
    let sets = problem.point_sets(s, &act, usable);
    crate::par::map(&problem.phases, |p| {
        if p.frames.iter().flatten().any(|&f| !usable[f]) {
            return None;
        }
        let l = problem.linearise(p, &sets)?;
        Some(-(&l.pinv * &l.z).rows(0, l.dims).into_owned())
    })
}
