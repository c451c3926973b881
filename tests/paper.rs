//! The paper's worked example (erratum E4, docs/model.md): what its printed inputs actually yield.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use sonocal::geometry::RotationMode;
use sonocal::paper::{run, run_all, AlphaReading, PRINTED_B};
use sonocal::solve::FitnessMode;

/// At the printed B the paper's own fitness is orders of magnitude above its 0.001 stop,
/// under either reading of α.
#[test]
fn printed_solution_does_not_reach_the_papers_stop() {
    for reading in [AlphaReading::MmPerPx, AlphaReading::PxPerMm] {
        let r = run(reading, RotationMode::Paper, FitnessMode::Paper, 1).expect("eight markers");
        let f = r.fitness_at_printed_b.expect("paper mode");
        eprintln!(
            "{}: F(B) = {f:.4e}, swarm+LM best {:.4e}",
            reading.label(),
            r.solution.fitness
        );
        assert!(f > 1.0, "{}: F at B = {f}", reading.label());
        // The solvers find lower values than B, and still not the paper's 0.001.
        assert!(r.solution.fitness < f);
        assert!(r.solution.fitness > 1e-3);
    }
    assert!((PRINTED_B[0].to_degrees() - 7.2).abs() < 1e-12);
}

#[test]
fn every_reported_combination_runs() {
    let runs = run_all(1);
    assert_eq!(runs.len(), 6);
    assert!(runs
        .iter()
        .all(|r| r.solution.fitness.is_finite() && r.solution.fitness <= r.solution.fitness_swarm));
}
