//! Levenberg–Marquardt refinement of a swarm solution on the same residuals, in f64
//! (an improvement over the paper; the fitness is reported before and after).
//!
//! Central-difference Jacobian (step 1e-6 rad or unit), damping `λ·diag(JᵀJ)`
//! (Marquardt's scaling), λ divided by 10 on an accepted step and multiplied by 10
//! on a rejected one. In `paper` mode each step is projected back into the paper's
//! bounds. In `paper` mode the search runs over `(cos θ/2, axis·sin θ/2)` (see
//! [`refine`]). Stops when the step or the relative decrease falls below 1e-14, or after
//! [`LM_MAX_ITER`] iterations.

use crate::geometry::{paper_matrix, RotationMode};
use crate::solve::fitness::{residuals, FitnessMode, MarkerObservation};
use crate::solve::pso::bounds;

pub const LM_MAX_ITER: u32 = 100;

#[derive(Debug, Clone, PartialEq)]
pub struct Refined {
    pub params: Vec<f64>,
    pub fitness: f64,
    pub iterations: u32,
}

fn project(mode: RotationMode, p: &mut [f64]) {
    match mode {
        RotationMode::Paper => {
            let (lo, hi) = bounds(mode);
            for (d, x) in p.iter_mut().enumerate() {
                *x = x.clamp(lo[d] as f64, hi[d] as f64);
            }
        }
        // The same rotation with its angle in [0, π], for the start and every step: a
        // start on the swarm's cube face (an angle up to π√3) would otherwise wander on
        // to rotation vectors tens of radians long, where the steps shrink and the
        // iterations run out (src/solve/solve_tests.rs).
        RotationMode::Unit => {
            let c = crate::solve::canonical(mode, p.to_vec());
            p.copy_from_slice(&c);
        }
    }
}

/// An axis component pinned at one of the paper's bounds (0 or 1) during refinement.
type Pinned = [Option<f64>; 3];

/// `q = (w, v)` from the search vector `x = (w, the free v_i…)`: a pinned component is
/// `v_i = a_i·√(1 − w²)` (axis component `a_i`).
fn q_of(x: &[f64], pinned: &Pinned) -> [f64; 4] {
    let w = x[0];
    let s = (1.0 - w * w).max(0.0).sqrt();
    let mut q = [w, 0.0, 0.0, 0.0];
    let mut k = 1;
    for i in 0..3 {
        q[i + 1] = match pinned[i] {
            Some(a) => a * s,
            None => {
                k += 1;
                x[k - 1]
            }
        };
    }
    q
}

/// The paper's bounds in `x`: `w ∈ [0, 1]` (θ ∈ [0, π]), each free `v_i ∈ [0, √(1 − w²)]`
/// (its axis component in [0, 1]).
fn project_x(x: &mut [f64]) {
    x[0] = x[0].clamp(0.0, 1.0);
    let s = (1.0 - x[0] * x[0]).max(0.0).sqrt();
    for v in &mut x[1..] {
        *v = v.clamp(0.0, s);
    }
}

/// The paper's `(θ, x, y, z)` of `q`; at θ = 0 the axis of `fallback`.
fn paper_of(q: &[f64; 4], fallback: &[f64]) -> Vec<f64> {
    let w = q[0].clamp(0.0, 1.0);
    let s = (1.0 - w * w).max(0.0).sqrt();
    if s <= 1e-300 {
        return vec![0.0, fallback[1], fallback[2], fallback[3]];
    }
    let mut p = vec![2.0 * w.acos()];
    p.extend(q[1..].iter().map(|v| (v / s).clamp(0.0, 1.0)));
    p
}

/// `paper` mode: LM over `q = (cos θ/2, axis·sin θ/2)`, where eq. 2 is quadratic. In
/// `(θ, axis)` the scale of θ against |axis| is nearly free for small θ and LM crawls
/// along that valley without converging (measured: 100 iterations, 0.35° between
/// neighbouring starts); in `q` it converges in a few. The bound `axis_i ≤ 1` is curved
/// in `q` (`v_i ≤ √(1 − w²)`), so an axis component that ends on a bound is pinned
/// there (eliminated from the search) and the rest re-solved, and a pinned component
/// whose gradient points back inside is released: an active-set loop, a few rounds.
fn refine_paper(fitness: FitnessMode, p: &[f64], markers: &[MarkerObservation]) -> Refined {
    let residual_q = |q: &[f64; 4], out: &mut Vec<f64>| {
        out.clear();
        let m = paper_matrix(q[0], q[1], q[2], q[3]);
        for mk in markers {
            let e = m * mk.q - mk.b;
            for (k, keep) in mk.mask(fitness).iter().enumerate() {
                if *keep {
                    out.push(e[k]);
                }
            }
        }
    };
    let cost_q = |q: &[f64; 4]| {
        let mut r = Vec::new();
        residual_q(q, &mut r);
        r.iter().map(|e| e * e).sum::<f64>()
    };
    let mut params = p.to_vec();
    let mut pinned: Pinned = [None; 3];
    let mut iterations = 0;
    for _round in 0..6 {
        let q0 = {
            let (s, c) = (params[0] / 2.0).sin_cos();
            [c, params[1] * s, params[2] * s, params[3] * s]
        };
        let mut x = vec![q0[0]];
        x.extend((0..3).filter(|&i| pinned[i].is_none()).map(|i| q0[i + 1]));
        let r = lm(x, |x, out| residual_q(&q_of(x, &pinned), out), project_x);
        iterations += r.iterations;
        let q = q_of(&r.params, &pinned);
        params = paper_of(&q, &params);
        // Pin free components that ended on a bound; release pinned ones whose cost
        // falls when moved inside.
        let mut next = pinned;
        for i in 0..3 {
            let a = params[i + 1];
            match pinned[i] {
                None if a >= 1.0 - 1e-9 => next[i] = Some(1.0),
                None if a <= 1e-9 => next[i] = Some(0.0),
                Some(bound) => {
                    let s = (1.0 - q[0] * q[0]).max(0.0).sqrt();
                    let mut inside = q;
                    let step = 1e-6 * s.max(1e-9);
                    inside[i + 1] += if bound > 0.5 { -step } else { step };
                    if cost_q(&inside) < cost_q(&q) {
                        next[i] = None;
                    }
                }
                None => {}
            }
        }
        if next == pinned {
            break;
        }
        pinned = next;
    }
    Refined {
        fitness: crate::solve::fitness::fitness_f64(RotationMode::Paper, fitness, &params, markers),
        params,
        iterations,
    }
}

/// Refines a swarm solution: in `unit` mode over the rotation vector, in `paper` mode
/// as `refine_paper` describes.
pub fn refine(
    mode: RotationMode,
    fitness: FitnessMode,
    start: &[f64],
    markers: &[MarkerObservation],
) -> Refined {
    let dims = mode.dims();
    let mut p = start[..dims].to_vec();
    project(mode, &mut p);
    match mode {
        RotationMode::Unit => {
            if fitness == FitnessMode::Full {
                if let Some(r) = closed_form(&p, markers) {
                    return r;
                }
            }
            lm(
                p,
                |x, out| residuals(mode, fitness, x, markers, out),
                |x| project(mode, x),
            )
        }
        RotationMode::Paper => refine_paper(fitness, &p, markers),
    }
}

/// The largest eigenvalue of Horn's matrix must lead the next by this share of it for the
/// closed form to be taken (below, the rotation is not fixed by the markers: a degenerate
/// set, all along one line through the centre, and the iterative search decides).
const CLOSED_FORM_GAP: f64 = 1e-9;

/// `unit` mode with the full fitness: `Σ |R q − b|²` over every marker is least at the
/// rotation Horn's closed form gives (Horn 1987, "Closed-form solution of absolute
/// orientation using unit quaternions"; no translation here: the rotation is about the
/// breast frame's origin): the unit quaternion of `N(Σ q bᵀ)`'s largest eigenvalue. The
/// exact minimum, in one pass over the markers; `None` when it is not unique
/// ([`CLOSED_FORM_GAP`]). The start is kept if its F is lower (rounding: the two are one
/// minimum), so that refinement never worsens its start. `iterations` is 1.
fn closed_form(start: &[f64], markers: &[MarkerObservation]) -> Option<Refined> {
    use nalgebra::{Matrix3, Matrix4, Quaternion, SymmetricEigen, UnitQuaternion};
    if markers.is_empty() {
        return None;
    }
    let mut h = Matrix3::<f64>::zeros();
    for m in markers {
        h += m.q * m.b.transpose();
    }
    let s = |i: usize, j: usize| h[(i, j)];
    #[rustfmt::skip]
    let n = Matrix4::new(
        s(0, 0) + s(1, 1) + s(2, 2), s(1, 2) - s(2, 1), s(2, 0) - s(0, 2), s(0, 1) - s(1, 0),
        s(1, 2) - s(2, 1), s(0, 0) - s(1, 1) - s(2, 2), s(0, 1) + s(1, 0), s(2, 0) + s(0, 2),
        s(2, 0) - s(0, 2), s(0, 1) + s(1, 0), -s(0, 0) + s(1, 1) - s(2, 2), s(1, 2) + s(2, 1),
        s(0, 1) - s(1, 0), s(2, 0) + s(0, 2), s(1, 2) + s(2, 1), -s(0, 0) - s(1, 1) + s(2, 2),
    );
    let eig = SymmetricEigen::new(n);
    let mut order = [0usize, 1, 2, 3];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let (top, next) = (eig.eigenvalues[order[0]], eig.eigenvalues[order[1]]);
    let scale = eig.eigenvalues.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    // (A NaN gap refuses too.)
    let unique = top - next > CLOSED_FORM_GAP * scale;
    if !unique {
        return None;
    }
    let v = eig.eigenvectors.column(order[0]);
    let q = UnitQuaternion::from_quaternion(Quaternion::new(v[0], v[1], v[2], v[3]));
    let rv = q.scaled_axis();
    let mut params = vec![rv.x, rv.y, rv.z];
    project(RotationMode::Unit, &mut params);
    let cost = |p: &[f64]| {
        crate::solve::fitness::fitness_f64(RotationMode::Unit, FitnessMode::Full, p, markers)
    };
    let (fit, at_start) = (cost(&params), cost(start));
    if !(fit.is_finite() && params.iter().all(|x| x.is_finite())) {
        return None;
    }
    let (params, fitness) = if at_start < fit {
        (start.to_vec(), at_start)
    } else {
        (params, fit)
    };
    Some(Refined {
        params,
        fitness,
        iterations: 1,
    })
}

/// Most search dimensions: three in `unit` mode, `w` and up to three free components in
/// `paper` mode.
const MAX_DIMS: usize = 4;

/// `a · x = b` for the `n × n` leading block, by Gaussian elimination with partial
/// pivoting (LU's); `None` when a pivot is exactly zero.
fn solve_small(
    mut a: [[f64; MAX_DIMS]; MAX_DIMS],
    mut b: [f64; MAX_DIMS],
    n: usize,
) -> Option<[f64; MAX_DIMS]> {
    for c in 0..n {
        let mut piv = c;
        for r in c + 1..n {
            if a[r][c].abs() > a[piv][c].abs() {
                piv = r;
            }
        }
        if a[piv][c] == 0.0 {
            return None;
        }
        a.swap(c, piv);
        b.swap(c, piv);
        for r in c + 1..n {
            let f = a[r][c] / a[c][c];
            for k in c..n {
                a[r][k] -= f * a[c][k];
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = [0.0; MAX_DIMS];
    for c in (0..n).rev() {
        let mut s = b[c];
        for k in c + 1..n {
            s -= a[c][k] * x[k];
        }
        x[c] = s / a[c][c];
    }
    Some(x)
}

/// Levenberg–Marquardt on `residual(x)` with every trial projected by `project`. The
/// Jacobian's columns are kept in one buffer and reduced straight to `JᵀJ` and `Jᵀr`
/// (at most [`MAX_DIMS`] square): nothing is allocated per iteration.
fn lm(
    start: Vec<f64>,
    residual: impl Fn(&[f64], &mut Vec<f64>),
    project: impl Fn(&mut [f64]),
) -> Refined {
    let dims = start.len();
    let mut p = start;
    let mut r = Vec::new();
    residual(&p, &mut r);
    let mut cost: f64 = r.iter().map(|e| e * e).sum();
    let m = r.len();
    if m == 0 || dims > MAX_DIMS {
        return Refined {
            params: p,
            fitness: cost,
            iterations: 0,
        };
    }
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let (mut rp, mut rm) = (Vec::new(), Vec::new());
    let mut jac = vec![0.0; m * dims];
    let mut trial = vec![0.0; dims];
    let h = 1e-6;
    while iterations < LM_MAX_ITER {
        iterations += 1;
        for d in 0..dims {
            trial.copy_from_slice(&p);
            trial[d] = p[d] + h;
            residual(&trial, &mut rp);
            trial[d] = p[d] - h;
            residual(&trial, &mut rm);
            for (j, (a, b)) in jac[d * m..(d + 1) * m].iter_mut().zip(rp.iter().zip(&rm)) {
                *j = (a - b) / (2.0 * h);
            }
        }
        let col = |d: usize| &jac[d * m..(d + 1) * m];
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let mut jtj = [[0.0; MAX_DIMS]; MAX_DIMS];
        let mut neg_jtr = [0.0; MAX_DIMS];
        for d in 0..dims {
            for e in 0..=d {
                let v = dot(col(d), col(e));
                jtj[d][e] = v;
                jtj[e][d] = v;
            }
            neg_jtr[d] = -dot(col(d), &r);
        }
        let mut accepted = false;
        let mut step_norm = 0.0;
        for _ in 0..12 {
            let mut a = jtj;
            for d in 0..dims {
                a[d][d] += lambda * jtj[d][d].max(1e-12);
            }
            let Some(delta) = solve_small(a, neg_jtr, dims) else {
                lambda *= 10.0;
                continue;
            };
            for (t, (x, dx)) in trial.iter_mut().zip(p.iter().zip(&delta)) {
                *t = x + dx;
            }
            project(&mut trial);
            residual(&trial, &mut rp);
            let trial_cost: f64 = rp.iter().map(|e| e * e).sum();
            if trial_cost.is_finite() && trial_cost <= cost {
                step_norm = trial
                    .iter()
                    .zip(&p)
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum::<f64>()
                    .sqrt();
                let decrease = cost - trial_cost;
                p.copy_from_slice(&trial);
                std::mem::swap(&mut r, &mut rp);
                let old = cost;
                cost = trial_cost;
                lambda = (lambda / 10.0).max(1e-12);
                accepted = true;
                if decrease <= 1e-14 * old.max(1e-300) {
                    step_norm = 0.0;
                }
                break;
            }
            lambda *= 10.0;
        }
        if !accepted || step_norm < 1e-14 {
            break;
        }
    }
    Refined {
        params: p,
        fitness: cost,
        iterations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{breast_rotation, describe_rotation, rotation_angle_between};
    use nalgebra::Vector3;

    /// Sixteen markers ~100 mm from the rotation centre, seen under a 7° rotation about an
    /// axis in the paper's octant, with ±0.3 mm of deterministic noise.
    fn markers() -> Vec<MarkerObservation> {
        let truth = breast_rotation(RotationMode::Unit, &[0.09, 0.07, 0.02]);
        let mut rng = crate::rng::SplitMix64::new(7);
        let mut u = || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
        (0..16)
            .map(|i| {
                let q = Vector3::new(100.0 * u(), 100.0 * u(), 30.0 + 20.0 * u());
                let b = truth * q + Vector3::new(0.6 * u(), 0.6 * u(), 0.6 * u());
                MarkerObservation {
                    curve: 1 + (i % 2) as u8,
                    index: (i / 2) as u8,
                    q,
                    b,
                }
            })
            .collect()
    }

    /// The closed form (unit mode, full fitness) against the iterative search on the
    /// same residuals: one rotation (the search stops within its tolerance of it) and
    /// never a higher F; on exact data, the truth.
    #[test]
    fn the_closed_form_is_the_iterative_minimum() {
        let obs = markers();
        let start = [0.05, 0.05, 0.05];
        let closed = refine(RotationMode::Unit, FitnessMode::Full, &start, &obs);
        assert_eq!(closed.iterations, 1, "the closed form was taken");
        let search = lm(
            start.to_vec(),
            |x, out| residuals(RotationMode::Unit, FitnessMode::Full, x, &obs, out),
            |x| project(RotationMode::Unit, x),
        );
        let apart = rotation_angle_between(
            &breast_rotation(RotationMode::Unit, &closed.params),
            &breast_rotation(RotationMode::Unit, &search.params),
        );
        assert!(apart < 1e-8, "{apart} rad");
        assert!(
            closed.fitness <= search.fitness * (1.0 + 1e-12),
            "{} {}",
            closed.fitness,
            search.fitness
        );
        let truth = [0.3, -1.2, 2.1];
        let r = breast_rotation(RotationMode::Unit, &truth);
        let exact: Vec<MarkerObservation> = obs
            .iter()
            .map(|m| MarkerObservation { b: r * m.q, ..*m })
            .collect();
        let got = refine(
            RotationMode::Unit,
            FitnessMode::Full,
            &[0.0, 0.0, 0.0],
            &exact,
        );
        let err = rotation_angle_between(&breast_rotation(RotationMode::Unit, &got.params), &r);
        assert!(err < 1e-12, "{err} rad");
        // Markers all on one line through the centre do not fix the rotation about it:
        // the iterative search decides.
        let line: Vec<MarkerObservation> = obs
            .iter()
            .map(|m| MarkerObservation {
                q: nalgebra::Vector3::new(1.0, 2.0, 3.0) * m.q.x,
                ..*m
            })
            .collect();
        assert!(closed_form(&start, &line).is_none());
    }

    /// Neighbouring starts end on one solution in the paper's rotation mode (the valley
    /// of `(θ, axis)` used to stop them 0.35° apart), and the refinement never worsens
    /// the start.
    #[test]
    fn paper_mode_refinement_settles_from_neighbouring_starts() {
        let obs = markers();
        for fitness in [FitnessMode::Full, FitnessMode::Paper] {
            let starts = [
                [0.20, 0.55, 0.45, 0.12],
                [0.13, 0.85, 0.66, 0.17],
                [0.125, 0.95, 0.70, 0.20],
            ];
            let solved: Vec<Refined> = starts
                .iter()
                .map(|s| refine(RotationMode::Paper, fitness, s, &obs))
                .collect();
            for (s, r) in starts.iter().zip(&solved) {
                let f0 = crate::solve::fitness::fitness_f64(RotationMode::Paper, fitness, s, &obs);
                assert!(
                    r.fitness <= f0,
                    "{fitness:?}: refined {} above start {f0}",
                    r.fitness
                );
            }
            let rot = |p: &[f64]| {
                let (_, _, rv) = describe_rotation(RotationMode::Paper, p);
                breast_rotation(RotationMode::Unit, &rv)
            };
            for r in &solved[1..] {
                let d =
                    rotation_angle_between(&rot(&solved[0].params), &rot(&r.params)).to_degrees();
                assert!(
                    d < 1e-4,
                    "{fitness:?}: {d}° between refined solutions {:?} {:?}",
                    solved[0].params,
                    r.params
                );
                let rel = (r.fitness - solved[0].fitness).abs() / solved[0].fitness;
                assert!(
                    rel < 1e-8,
                    "{fitness:?}: fitness {} vs {}",
                    r.fitness,
                    solved[0].fitness
                );
            }
        }
    }
}
