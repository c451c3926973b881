//! Tests of [`super`] (solve) on a whole calibration's phases.

#![allow(clippy::expect_used)]

use super::refine::{refine, LM_MAX_ITER};
use super::solve;
use crate::calibrate::{calibrate, observations, CalibrationConfig, Progress};
use crate::sim::{simulate, Fidelity, Scenario};

/// A swarm that collapsed on its cube's face (family member 113 with a 5 ms frame-clock
/// jitter, cycle 0 phase 63: F = 7 431 mm², one component at π, stopped on stagnation
/// after 39 iterations). Its refinement used to wander to rotation vectors tens of
/// radians long and stop at the iteration limit with F nine times the minimum (0.31 mm
/// RMS: under the restart bar, so it stood, 0.35° off). Now the refinement keeps the
/// angle within [0, π] and reaches the minimum from there, and a swarm answer that
/// implausible is run again anyway.
#[test]
fn a_swarm_collapsed_on_its_cube_face_still_reaches_the_minimum() {
    let mut sim = Scenario::Random.config(Fidelity::Realistic, 2, 113);
    sim.motion.frame_jitter_s = 5e-3;
    let ds = simulate(&sim, &|| {});
    let cfg = CalibrationConfig::default();
    // The phase as the calibration solves it: the shared parameters it estimates applied.
    let cal = calibrate(&ds, &cfg, &Progress::default()).expect("cal");
    let p = cal
        .phases
        .iter()
        .find(|p| p.cycle == 0 && p.phase == 63)
        .expect("phase");
    let obs = observations(&ds, &cal.frames, p.frames);
    let solver = cfg.solver();
    let s = solve(&solver, 63, &obs).expect("solved");
    // The truth's neighbourhood: the minimum.
    let truth = ds
        .truth
        .as_ref()
        .expect("truth")
        .rotation(0, 63)
        .expect("phase");
    let best = refine(cfg.rotation, cfg.fitness, &truth, &obs);
    eprintln!("{s:?}, minimum {}", best.fitness);
    // The first swarm collapses here (else the test needs another phase).
    let problem = super::fitness::swarm_problem(&obs, cfg.fitness);
    let first = super::pso::solve_phase(cfg.rotation, &problem, &cfg.swarm, solver.seed, 63);
    assert!(
        first.fitness > 1000.0,
        "{first:?}: the test needs another phase"
    );
    assert!(s.restarts >= 1, "{s:?}");
    assert!(
        s.fitness <= best.fitness * (1.0 + 1e-6),
        "{s:?} vs {}",
        best.fitness
    );
    // The refinement alone from the collapsed answer, as it was handed over.
    let face: Vec<f64> = first.params[..3].iter().map(|&x| x as f64).collect();
    let r = refine(cfg.rotation, cfg.fitness, &face, &obs);
    assert!(r.iterations < LM_MAX_ITER, "{r:?}");
    assert!(
        r.fitness <= best.fitness * (1.0 + 1e-6),
        "{r:?} vs {}",
        best.fitness
    );
}
