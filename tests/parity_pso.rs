//! The swarm on the GPU against its CPU twin (contract in `src/gpu/pso.rs`).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use sonocal::calibrate::{
    assign_identities, detect_frames, observations, solve_phases, Backend, CalibrationConfig,
    GpuKernels,
};
use sonocal::geometry::{breast_rotation, describe_rotation, rotation_angle_between, RotationMode};
use sonocal::gpu::pso::PsoKernel;
use sonocal::rng::swarm_uniform;
use sonocal::sim::{simulate, Fidelity, SimConfig};
use sonocal::solve::{fitness, pso, refine, FitnessMode, MarkerObservation, SwarmConfig};

#[test]
fn pso_draws_identical_random_numbers() {
    let Some(ctx) = common::gpu() else { return };
    let k = PsoKernel::new(&ctx).expect("kernel");
    for (seed, phase) in [(1u32, 0u32), (0xDEAD_BEEF, 89), (7, 1234)] {
        let gpu = k
            .random_numbers(&ctx, seed, phase, 4 * 1024)
            .expect("probe");
        for (i, g) in gpu.iter().enumerate() {
            let i = i as u32;
            let cpu = swarm_uniform(seed, phase, i % 64, (i / 64) % 16, i / 1024);
            assert_eq!(
                g.to_bits(),
                cpu.to_bits(),
                "seed {seed} phase {phase} draw {i}: GPU {g} CPU {cpu}"
            );
        }
    }
}

fn phase_observations(seed: u64) -> Vec<Vec<MarkerObservation>> {
    let ds = simulate(&SimConfig::new(Fidelity::Realistic, 1, seed), &|| {});
    let cfg = CalibrationConfig::default();
    let frames =
        assign_identities(&ds, &detect_frames(&ds, &cfg, &|| {}).expect("detect")).expect("ids");
    solve_phases(
        &ds,
        &frames,
        &CalibrationConfig {
            refine: false,
            ..cfg
        },
        &|| {},
    )
    .iter()
    .map(|p| observations(&ds, &frames, p.frames))
    .collect()
}

/// `max_deg`: the bar on the refined solutions' difference.
fn compare(rotation: RotationMode, fitness_mode: FitnessMode, max_deg: Option<f64>) {
    let Some(ctx) = common::gpu() else { return };
    let kernel = PsoKernel::new(&ctx).expect("kernel");
    let obs = phase_observations(3);
    let sc = SwarmConfig::default();
    let seed = 1u32;
    let problems: Vec<(u32, fitness::SwarmProblem)> = obs
        .iter()
        .enumerate()
        .map(|(k, o)| (k as u32, fitness::swarm_problem(o, fitness_mode)))
        .collect();
    let gpu = kernel
        .run(&ctx, rotation, &sc, seed, &problems)
        .expect("gpu swarm");
    let mut same_stop = 0;
    let mut worst = 0.0f64;
    let mut worst_fit = 0.0f64;
    for ((k, p), g) in problems.iter().zip(&gpu) {
        let c = pso::solve_phase(rotation, p, &sc, seed, *k);
        same_stop += (c.stop == g.stop) as usize;
        let dims = rotation.dims();
        let refine_from = |x: &[f32; 4]| {
            let start: Vec<f64> = x[..dims].iter().map(|&v| v as f64).collect();
            let r = refine::refine(rotation, fitness_mode, &start, &obs[*k as usize]);
            let (_, _, rv) = describe_rotation(rotation, &r.params);
            (breast_rotation(RotationMode::Unit, &rv), r.fitness)
        };
        let ((rc, fc), (rg, fg)) = (refine_from(&c.params), refine_from(&g.params));
        let e = rotation_angle_between(&rc, &rg).to_degrees();
        worst = worst.max(e);
        worst_fit = worst_fit.max((fc - fg).abs() / fc.max(1e-9));
    }
    let frac = same_stop as f64 / problems.len() as f64;
    eprintln!("{rotation:?}/{fitness_mode:?} on {}: same stop rule {:.1}%, worst refined difference {worst:.2e}°, refined fitness {worst_fit:.2e} relative", ctx.describe(), 100.0 * frac);
    assert!(
        frac >= 0.95,
        "same stop rule in only {:.1}% of phases",
        100.0 * frac
    );
    if let Some(max_deg) = max_deg {
        assert!(worst <= max_deg, "refined solutions differ by {worst}°");
    }
}

#[test]
fn pso_close_to_cpu_full_unit() {
    compare(RotationMode::Unit, FitnessMode::Full, Some(0.01));
}

#[test]
fn pso_close_to_cpu_paper_unit() {
    compare(RotationMode::Unit, FitnessMode::Paper, Some(0.01));
}

/// The paper's rotation (eq. 2–3, not normalised) with the full fitness: the minimum lies
/// in a nearly flat valley of `(θ, axis)`, often on the axis bound; the refinement runs in
/// `(cos θ/2, axis·sin θ/2)` with bound components pinned (src/solve/refine.rs), so nearby
/// starts end on one solution (before: 0.35° apart after 100 crawling iterations).
#[test]
fn pso_close_to_cpu_full_paper_rotation() {
    compare(RotationMode::Paper, FitnessMode::Full, Some(0.01));
}

#[test]
fn pso_close_to_cpu_paper_paper() {
    compare(RotationMode::Paper, FitnessMode::Paper, Some(0.01));
}

/// The whole calibration with detection and the swarm on the GPU.
fn calibrate_on_gpu(
    ctx: &sonocal::gpu::GpuContext,
    kernels: &GpuKernels,
    ds: &sonocal::Dataset,
    cfg: &CalibrationConfig,
) -> sonocal::calibrate::Calibration {
    let backend = Backend::Gpu { ctx, kernels };
    sonocal::calibrate::calibrate_on(ds, cfg, backend, &Default::default()).expect("calibration")
}

/// `calibrate --backend gpu` detects the markers and runs the swarm on the GPU, says so
/// in the result, and gives the CPU's per-phase solutions after refinement.
#[test]
fn calibrate_on_gpu_matches_cpu() {
    let Some(ctx) = common::gpu() else { return };
    let kernels = GpuKernels::new(&ctx).expect("kernels");
    let ds = simulate(&SimConfig::new(Fidelity::Realistic, 2, 6), &|| {});
    let cfg = CalibrationConfig::default();
    let gpu = calibrate_on_gpu(&ctx, &kernels, &ds, &cfg);
    let cpu = sonocal::calibrate::calibrate(&ds, &cfg, &Default::default()).expect("cpu");
    assert_eq!(gpu.backend.name, "gpu");
    assert_eq!(gpu.backend.stages, vec!["markers", "swarm"]);
    assert!(gpu.backend.fallback.is_none());
    let mut worst = 0.0f64;
    for (a, b) in cpu.phases.iter().zip(&gpu.phases) {
        let (ra, rb) = (
            cpu.rotation(a).expect("cpu solved"),
            gpu.rotation(b).expect("gpu solved"),
        );
        worst = worst.max(rotation_angle_between(&ra, &rb).to_degrees());
    }
    eprintln!("180 phases, worst CPU/GPU difference {worst:.2e}°");
    assert!(worst <= 0.01, "{worst}°");
    let json = sonocal::report::result_json(&ds, &gpu);
    assert_eq!(json["backend"], "gpu");
    assert_eq!(
        json["backend_stages"],
        serde_json::json!(["markers", "swarm"])
    );
    assert!(json["adapter"].as_str().is_some());
}

/// A GPU failure in the middle of a run falls back to the CPU for that stage of the run
/// and says so (provoked here by a swarm larger than one workgroup, after the markers
/// were detected on the GPU).
#[test]
fn gpu_failure_falls_back_to_cpu() {
    let Some(ctx) = common::gpu() else { return };
    let kernels = GpuKernels::new(&ctx).expect("kernels");
    let ds = simulate(&SimConfig::new(Fidelity::Ideal, 1, 2), &|| {});
    let mut cfg = CalibrationConfig::default();
    cfg.swarm.particles = 100;
    let cal = calibrate_on_gpu(&ctx, &kernels, &ds, &cfg);
    assert_eq!(
        cal.backend.stages,
        vec!["markers"],
        "detection stayed on the GPU"
    );
    let why = cal.backend.fallback.as_deref().expect("says why");
    assert!(why.contains("particles") && why.contains("CPU"), "{why}");
    assert!(cal.phases.iter().all(|p| p.solution.is_some()));
    assert_eq!(
        sonocal::report::result_json(&ds, &cal)["backend_fallback"].as_str(),
        Some(why)
    );
}
