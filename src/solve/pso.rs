//! The particle swarm of the paper (§5; errata E1 and E5, docs/model.md).
//!
//! Synchronous PSO in f32, shaped like its GPU twin (one workgroup per phase):
//!
//! * initial positions `x = lo + u·(hi − lo)` with `u = swarm_uniform(seed, phase,
//!   particle, 0, d)`; initial velocities 0; personal bests = initial positions;
//! * iteration `s ≥ 1`, per particle and dimension, with `r1 = u(…, s, 2d)` and
//!   `r2 = u(…, s, 2d + 1)`:
//!   `v = ω·v + c1·r1·(p − x) + c2·r2·(g − x)` (standard PSO, erratum E1), clamped to
//!   `±vmax_fraction·(hi − lo)`; `x += v`; a position past a bound is clamped to the
//!   bound and that velocity component set to 0 (an absorbing wall);
//! * after all particles moved: personal bests update where strictly better; the
//!   global best is the argmin of the personal bests, lowest index on ties;
//! * stop rules, checked in this order after each iteration (and the target also on
//!   the initial swarm): `target` (global best ≤ target fitness), `stagnation` (the
//!   global best improved by less than `stall_rel`·best over `stall_iters`
//!   iterations), `max_iter`.

use serde::{Deserialize, Serialize};

use crate::geometry::RotationMode;
use crate::rng::{pcg_hash, swarm_uniform};
use crate::solve::fitness::{fitness_batch, SwarmProblem, LANES};

/// Paper §6.4: N = 50.
pub const PSO_PARTICLES: usize = 50;
/// Largest parameter count of any rotation mode.
pub const PSO_MAX_DIMS: usize = 4;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SwarmConfig {
    pub particles: usize,
    /// ω (paper: 0.8).
    pub inertia: f32,
    /// c1 (paper: 0.5).
    pub c1: f32,
    /// c2 (paper: 0.5).
    pub c2: f32,
    pub max_iter: u32,
    /// Stop when the best fitness is at or below this (paper: 0.001).
    pub target: f32,
    pub stall_iters: u32,
    pub stall_rel: f32,
    /// Velocity limit per dimension, as a fraction of the bound's width.
    pub vmax_fraction: f32,
}

impl Default for SwarmConfig {
    fn default() -> Self {
        SwarmConfig {
            particles: PSO_PARTICLES,
            inertia: 0.8,
            c1: 0.5,
            c2: 0.5,
            max_iter: 300,
            target: 1e-3,
            stall_iters: 25,
            stall_rel: 1e-3,
            vmax_fraction: 0.25,
        }
    }
}

/// Which stop rule ended a phase's swarm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopRule {
    Target,
    MaxIter,
    Stagnation,
}

impl StopRule {
    pub fn name(self) -> &'static str {
        match self {
            StopRule::Target => "target",
            StopRule::MaxIter => "max_iter",
            StopRule::Stagnation => "stagnation",
        }
    }
}

/// Search bounds of each rotation mode.
pub fn bounds(mode: RotationMode) -> ([f32; PSO_MAX_DIMS], [f32; PSO_MAX_DIMS]) {
    use std::f32::consts::PI;
    match mode {
        // Paper §5 item 1.
        RotationMode::Paper => ([0.0, 0.0, 0.0, 0.0], [PI, 1.0, 1.0, 1.0]),
        // The rotation-vector cube of half-width π holds every rotation.
        RotationMode::Unit => ([-PI, -PI, -PI, 0.0], [PI, PI, PI, 0.0]),
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SwarmResult {
    pub params: [f32; PSO_MAX_DIMS],
    pub fitness: f32,
    /// Iterations run after the initial swarm.
    pub iterations: u32,
    pub stop: StopRule,
}

/// The hash of `(seed, phase)`, shared by every draw of a phase.
#[inline]
fn phase_key(seed: u32, phase: u32) -> u32 {
    pcg_hash(pcg_hash(seed) ^ phase)
}

/// `u = (h >> 8)·2⁻²⁴`.
#[inline(always)]
fn unit(h: u32) -> f32 {
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// [`swarm_uniform`] with the phase's part of the hash already taken.
#[inline(always)]
fn draw(key: u32, particle: u32, iteration: u32, dimension: u32) -> f32 {
    unit(pcg_hash(
        pcg_hash(pcg_hash(key ^ particle) ^ iteration) ^ dimension,
    ))
}

/// Runs the swarm for one phase.
///
/// Particles are stored by dimension (`x[d][j]`) in blocks of [`LANES`] so that the
/// update and the fitness run on all particles of a block at once; the arithmetic of
/// each particle is the scalar sequence described in the module docs.
pub fn solve_phase(
    mode: RotationMode,
    problem: &SwarmProblem,
    config: &SwarmConfig,
    seed: u32,
    phase: u32,
) -> SwarmResult {
    let dims = mode.dims();
    let n = config.particles.max(1);
    let blocks = n.div_ceil(LANES);
    let (lo, hi) = bounds(mode);
    let mut vmax = [0.0f32; PSO_MAX_DIMS];
    for d in 0..dims {
        vmax[d] = config.vmax_fraction * (hi[d] - lo[d]);
    }
    let key = phase_key(seed, phase);
    debug_assert_eq!(draw(key, 3, 4, 5), swarm_uniform(seed, phase, 3, 4, 5));

    // Padding lanes (past particle n − 1) copy particle 0 and are never read back.
    let mut x = vec![[[0.0f32; LANES]; PSO_MAX_DIMS]; blocks];
    let mut v = vec![[[0.0f32; LANES]; PSO_MAX_DIMS]; blocks];
    for (b, xb) in x.iter_mut().enumerate() {
        for d in 0..dims {
            for l in 0..LANES {
                let j = (b * LANES + l) as u32;
                let j = if (j as usize) < n { j } else { 0 };
                let u = draw(key, j, 0, d as u32);
                xb[d][l] = lo[d] + u * (hi[d] - lo[d]);
            }
        }
    }
    let mut pbest = x.clone();
    let mut pfit = vec![[f32::INFINITY; LANES]; blocks];
    for (b, xb) in x.iter().enumerate() {
        pfit[b] = fitness_batch(mode, xb, problem);
    }
    // Lowest index wins ties, as `argmin`.
    let best = |pf: &[[f32; LANES]]| -> usize {
        let mut g = 0;
        for j in 1..n {
            let f = pf[j / LANES][j % LANES];
            let fg = pf[g / LANES][g % LANES];
            if f < fg || (fg.is_nan() && !f.is_nan()) {
                g = j;
            }
        }
        g
    };
    let mut g = best(&pfit);
    let mut gfit = pfit[g / LANES][g % LANES];

    let mut stall_ref = gfit;
    let mut stall_count = 0u32;
    let mut iterations = 0u32;
    let stop = if gfit <= config.target {
        StopRule::Target
    } else {
        loop {
            iterations += 1;
            let s = iterations;
            let gpos: [f32; PSO_MAX_DIMS] = std::array::from_fn(|d| pbest[g / LANES][d][g % LANES]);
            for b in 0..blocks {
                // The (particle, iteration) part of each draw's hash, shared by its dimensions.
                let mut base = [0u32; LANES];
                for l in 0..LANES {
                    base[l] = pcg_hash(pcg_hash(key ^ (b * LANES + l) as u32) ^ s);
                }
                for d in 0..dims {
                    let mut r1 = [0f32; LANES];
                    let mut r2 = [0f32; LANES];
                    for l in 0..LANES {
                        r1[l] = unit(pcg_hash(base[l] ^ (2 * d as u32)));
                        r2[l] = unit(pcg_hash(base[l] ^ (2 * d as u32 + 1)));
                    }
                    let (xb, vb, pb) = (&mut x[b][d], &mut v[b][d], &pbest[b][d]);
                    let (lo, hi, vmax, gd) = (lo[d], hi[d], vmax[d], gpos[d]);
                    for l in 0..LANES {
                        let vel = config.inertia * vb[l]
                            + config.c1 * r1[l] * (pb[l] - xb[l])
                            + config.c2 * r2[l] * (gd - xb[l]);
                        let vel = vel.max(-vmax).min(vmax);
                        let pos = xb[l] + vel;
                        let out = pos < lo || pos > hi;
                        xb[l] = pos.max(lo).min(hi);
                        vb[l] = if out { 0.0 } else { vel };
                    }
                }
                let f = fitness_batch(mode, &x[b], problem);
                for l in 0..LANES {
                    if f[l] < pfit[b][l] {
                        pfit[b][l] = f[l];
                        for d in 0..dims {
                            pbest[b][d][l] = x[b][d][l];
                        }
                    }
                }
            }
            g = best(&pfit);
            gfit = pfit[g / LANES][g % LANES];

            if gfit <= config.target {
                break StopRule::Target;
            }
            if gfit < stall_ref - config.stall_rel * stall_ref {
                stall_ref = gfit;
                stall_count = 0;
            } else {
                stall_count += 1;
                if stall_count >= config.stall_iters {
                    break StopRule::Stagnation;
                }
            }
            if s >= config.max_iter {
                break StopRule::MaxIter;
            }
        }
    };
    let params = std::array::from_fn(|d| pbest[g / LANES][d][g % LANES]);
    SwarmResult {
        params,
        fitness: gfit,
        iterations,
        stop,
    }
}

/// Index of the smallest value; the lowest index wins ties (and NaN never wins).
pub fn argmin(values: &[f32]) -> usize {
    let mut best = 0;
    for (i, &f) in values.iter().enumerate().skip(1) {
        if f < values[best] || (values[best].is_nan() && !f.is_nan()) {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn argmin_lowest_index_on_ties() {
        assert_eq!(argmin(&[3.0, 1.0, 1.0, 2.0]), 1);
        assert_eq!(argmin(&[f32::NAN, 1.0, 0.5]), 2);
        assert_eq!(argmin(&[2.0]), 0);
    }
}
