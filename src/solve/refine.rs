//! Levenberg–Marquardt refinement of a swarm solution on the same residuals, in f64
//! (SPEC §5: an improvement over the paper; the fitness is reported before and after).
//!
//! Central-difference Jacobian (step 1e-6 rad or unit), damping `λ·diag(JᵀJ)`
//! (Marquardt's scaling), λ divided by 10 on an accepted step and multiplied by 10
//! on a rejected one. In `paper` mode each step is projected back into the paper's
//! bounds. Stops when the step or the relative decrease falls below 1e-14, or after
//! [`LM_MAX_ITER`] iterations.

use nalgebra::{DMatrix, DVector};

use crate::geometry::RotationMode;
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
    if mode == RotationMode::Paper {
        let (lo, hi) = bounds(mode);
        for (d, x) in p.iter_mut().enumerate() {
            *x = x.clamp(lo[d] as f64, hi[d] as f64);
        }
    }
}

pub fn refine(
    mode: RotationMode,
    fitness: FitnessMode,
    start: &[f64],
    markers: &[MarkerObservation],
) -> Refined {
    let dims = mode.dims();
    let mut p = start[..dims].to_vec();
    project(mode, &mut p);
    let mut r = Vec::new();
    residuals(mode, fitness, &p, markers, &mut r);
    let mut cost: f64 = r.iter().map(|e| e * e).sum();
    let m = r.len();
    if m == 0 {
        return Refined {
            params: p,
            fitness: cost,
            iterations: 0,
        };
    }
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let (mut rp, mut rm) = (Vec::new(), Vec::new());
    let h = 1e-6;
    while iterations < LM_MAX_ITER {
        iterations += 1;
        let mut jac = DMatrix::<f64>::zeros(m, dims);
        for d in 0..dims {
            let mut pp = p.clone();
            let mut pm = p.clone();
            pp[d] += h;
            pm[d] -= h;
            residuals(mode, fitness, &pp, markers, &mut rp);
            residuals(mode, fitness, &pm, markers, &mut rm);
            for i in 0..m {
                jac[(i, d)] = (rp[i] - rm[i]) / (2.0 * h);
            }
        }
        let rv = DVector::from_column_slice(&r);
        let jtj = jac.transpose() * &jac;
        let jtr = jac.transpose() * rv;
        let mut accepted = false;
        let mut step_norm = 0.0;
        for _ in 0..12 {
            let mut a = jtj.clone();
            for d in 0..dims {
                a[(d, d)] += lambda * jtj[(d, d)].max(1e-12);
            }
            let Some(delta) = a.lu().solve(&(-&jtr)) else {
                lambda *= 10.0;
                continue;
            };
            let mut trial: Vec<f64> = p.iter().zip(delta.iter()).map(|(x, dx)| x + dx).collect();
            project(mode, &mut trial);
            residuals(mode, fitness, &trial, markers, &mut rp);
            let trial_cost: f64 = rp.iter().map(|e| e * e).sum();
            if trial_cost.is_finite() && trial_cost <= cost {
                step_norm = trial
                    .iter()
                    .zip(&p)
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum::<f64>()
                    .sqrt();
                let decrease = cost - trial_cost;
                p = trial;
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
