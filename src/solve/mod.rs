//! The per-phase solver: the swarm (global search, f32, same on CPU and GPU) and
//! the Levenberg–Marquardt refinement (local, f64). Uses geometry and rng only.

pub mod fitness;
pub mod pso;
pub mod refine;

#[cfg(test)]
mod solve_tests;

use serde::Serialize;

pub use fitness::{FitnessMode, MarkerObservation};
pub use pso::{StopRule, SwarmConfig};

use crate::geometry::RotationMode;

/// Everything the solver reports for one phase.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PhaseSolution {
    /// Parameters in the rotation mode's own layout (`θ, x, y, z` or a rotation vector).
    pub params: Vec<f64>,
    /// F at the swarm's best, recomputed in f64.
    pub fitness_swarm: f64,
    /// F after refinement (equal to `fitness_swarm` when refinement is off).
    pub fitness: f64,
    pub iterations: u32,
    pub stop: StopRule,
    pub refine_iterations: u32,
    /// Extra swarm runs because the first answer was implausible ([`RESTART_RMS_MM`]).
    pub restarts: u32,
}

/// An answer whose residuals' RMS exceeds this is implausible for tracked skin markers
/// (they sit at 0.1–0.3 mm RMS on this rig's data): the swarm has stopped in a local
/// minimum. Seen once in 9 360 phases of a 10-minute live run (F = 744 mm², θ 5.5°
/// instead of 7.3°). So is a swarm whose own answer exceeds it even where the
/// refinement brought it under: a swarm collapsed on its cube's face (F = 7 431 mm²,
/// 17.6 mm RMS, one component at π) hands the refinement a start it cannot converge
/// from in its iterations (it stopped at 0.31 mm RMS, F nine times the phase's minimum).
pub const RESTART_RMS_MM: f64 = 1.0;
/// Swarm runs after the first, at most; the lowest refined F wins.
pub const MAX_RESTARTS: u32 = 3;

/// In `unit` mode the rotation vector with angle in `[0, π]` (the swarm's cube reaches
/// angles up to π√3, which name the same rotations); `paper` parameters are left as solved.
pub fn canonical(mode: RotationMode, params: Vec<f64>) -> Vec<f64> {
    match mode {
        RotationMode::Unit => {
            let r =
                nalgebra::Rotation3::new(nalgebra::Vector3::new(params[0], params[1], params[2]));
            let rv = r.scaled_axis();
            vec![rv.x, rv.y, rv.z]
        }
        RotationMode::Paper => params,
    }
}

/// Solver settings shared by every phase.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolverConfig {
    pub rotation: RotationMode,
    pub fitness: FitnessMode,
    pub swarm: SwarmConfig,
    pub refine: bool,
    pub seed: u32,
}

/// Solves one phase: swarm, then refinement. `None` when the phase has no markers.
pub fn solve(
    config: &SolverConfig,
    phase_key: u32,
    markers: &[MarkerObservation],
) -> Option<PhaseSolution> {
    if markers.is_empty() {
        return None;
    }
    let swarm = swarm(config, phase_key, markers);
    Some(refined(config, phase_key, markers, &swarm))
}

/// The swarm's answer for one phase (the first half of [`solve`]).
pub fn swarm(
    config: &SolverConfig,
    phase_key: u32,
    markers: &[MarkerObservation],
) -> pso::SwarmResult {
    let problem = fitness::swarm_problem(markers, config.fitness);
    pso::solve_phase(
        config.rotation,
        &problem,
        &config.swarm,
        config.seed,
        phase_key,
    )
}

/// The second half of [`solve`]: the swarm's answer refined, and the phase solved again
/// from fresh seeds when it is implausible.
pub fn refined(
    config: &SolverConfig,
    phase_key: u32,
    markers: &[MarkerObservation],
    swarm: &pso::SwarmResult,
) -> PhaseSolution {
    restart_if_implausible(config, phase_key, markers, finish(config, swarm, markers))
}

/// RMS of the fitness's residual components, mm.
pub fn residual_rms(
    config: &SolverConfig,
    solution: &PhaseSolution,
    markers: &[MarkerObservation],
) -> f64 {
    rms_of(config, solution.fitness, markers)
}

/// RMS of the residual components whose squares sum to `f`, mm.
fn rms_of(config: &SolverConfig, f: f64, markers: &[MarkerObservation]) -> f64 {
    let n: usize = markers
        .iter()
        .map(|m| m.mask(config.fitness).iter().filter(|k| **k).count())
        .sum();
    (f / n.max(1) as f64).sqrt()
}

/// Two refined F within this share of each other are one minimum, reached twice.
pub const SAME_MINIMUM_REL: f64 = 1e-9;

/// Runs the swarm again on other random draws (the seed varied per restart, the phase
/// key kept) while the answer is implausible — the refined residuals, or the swarm's
/// own before refinement, above [`RESTART_RMS_MM`] RMS — up to [`MAX_RESTARTS`] times,
/// and keeps the lowest refined F (a plausible answer at the best's minimum, within
/// [`SAME_MINIMUM_REL`], before an implausible one). Deterministic; the same on every
/// backend (the GPU's first answer is restarted here, on the CPU).
pub fn restart_if_implausible(
    config: &SolverConfig,
    phase_key: u32,
    markers: &[MarkerObservation],
    first: PhaseSolution,
) -> PhaseSolution {
    let mut best = first;
    let mut runs = 0;
    let implausible = |s: &PhaseSolution| {
        rms_of(config, s.fitness.max(s.fitness_swarm), markers) > RESTART_RMS_MM
    };
    while runs < MAX_RESTARTS && implausible(&best) {
        runs += 1;
        let draws = SolverConfig {
            seed: config.seed ^ runs.wrapping_mul(0x9E37_79B9),
            ..*config
        };
        let s = finish(config, &swarm(&draws, phase_key, markers), markers);
        // A plausible answer at the same minimum (F within rounding of the best's: the
        // refinement took an implausible swarm there too) is taken, and ends the
        // restarts: which of two equal minima is "lower" is rounding's choice.
        let same_minimum = s.fitness <= best.fitness * (1.0 + SAME_MINIMUM_REL);
        if s.fitness < best.fitness || (same_minimum && implausible(&best) && !implausible(&s)) {
            best = s;
        }
    }
    best.restarts = runs;
    best
}

/// A solved phase refined again from `start` on new observations (the shared parameters
/// moved): the swarm's record is kept, the parameters and the fitness are the
/// refinement's.
pub fn repolish(
    config: &SolverConfig,
    old: &PhaseSolution,
    start: &[f64],
    markers: &[MarkerObservation],
) -> PhaseSolution {
    let dims = config.rotation.dims();
    let (params, fit, iters) = if config.refine {
        let r = refine::refine(config.rotation, config.fitness, &start[..dims], markers);
        (r.params, r.fitness, r.iterations)
    } else {
        let p = start[..dims].to_vec();
        let f = fitness::fitness_f64(config.rotation, config.fitness, &p, markers);
        (p, f, 0)
    };
    PhaseSolution {
        params: canonical(config.rotation, params),
        fitness: fit,
        refine_iterations: old.refine_iterations + iters,
        ..old.clone()
    }
}

/// Everything after the swarm, wherever it ran: F at its best in f64, the refinement,
/// and the canonical parameters.
pub fn finish(
    config: &SolverConfig,
    swarm: &pso::SwarmResult,
    markers: &[MarkerObservation],
) -> PhaseSolution {
    let dims = config.rotation.dims();
    let start: Vec<f64> = swarm.params[..dims].iter().map(|&x| x as f64).collect();
    let fitness_swarm = fitness::fitness_f64(config.rotation, config.fitness, &start, markers);
    let (params, fit, refine_iterations) = if config.refine {
        // Refinement only ever accepts decreasing steps.
        let r = refine::refine(config.rotation, config.fitness, &start, markers);
        (r.params, r.fitness, r.iterations)
    } else {
        (start, fitness_swarm, 0)
    };
    PhaseSolution {
        params: canonical(config.rotation, params),
        fitness_swarm,
        fitness: fit,
        iterations: swarm.iterations,
        stop: swarm.stop,
        refine_iterations,
        restarts: 0,
    }
}
