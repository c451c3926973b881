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
use sonocal::solve::{self as solve, fitness, pso, FitnessMode, MarkerObservation, SwarmConfig};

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
    let frames = assign_identities(
        &ds,
        &detect_frames(&ds, &cfg, &|| {}).expect("detect"),
        cfg.detector,
    )
    .expect("ids");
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

/// `max_deg`: the bar on the difference between the solutions users get — the swarm, the
/// refinement and the restarts of implausible answers ([`solve::solve`] on the CPU,
/// [`sonocal::backend::finish_swarm`] after the GPU's swarm); `apart`: how many of the 90
/// phases may miss it because the f32 trajectories ended in different minima of a
/// multimodal fitness (the paper's), each answer then plausible on its own (residual RMS
/// within [`solve::RESTART_RMS_MM`]; which of the two is lower is chance, reported).
fn compare(rotation: RotationMode, fitness_mode: FitnessMode, max_deg: Option<f64>, apart: usize) {
    compare_on(
        3,
        rotation,
        fitness_mode,
        max_deg,
        apart,
        same_stop_bar(rotation, fitness_mode),
    );
}

/// The share of phases whose swarms must stop by the same rule: 95 % (100 % measured over
/// 8 cycles), except the paper's rotation with the paper's fitness, where it ranged
/// 90–98 % over those cycles (its flat valley lets rounding decide between stagnation and
/// the iteration cap): 85 % there.
fn same_stop_bar(rotation: RotationMode, fitness_mode: FitnessMode) -> f64 {
    match (rotation, fitness_mode) {
        (RotationMode::Paper, FitnessMode::Paper) => 0.85,
        _ => 0.95,
    }
}

/// The bar on refined CPU/GPU solutions, degrees: the README's figures are 8.6e-6° over
/// 8 cycles × 4 modes and 1.7e-6° for the whole calibration; 1e-4° leaves a margin of
/// ~12× for another adapter's rounding while any real disagreement (another minimum, a
/// refinement stopped early: 1e-3° and up) still fails.
const REFINED_BAR_DEG: f64 = 1e-4;

/// The size of the terms the f32 fitness cancels (`quad − 2·lin + c` of unit-row
/// rotations against centred moments, and the mean term): its rounding error is a few
/// ulps of this, whatever the (small) fitness left.
fn cancellation_scale(p: &fitness::SwarmProblem) -> f32 {
    p.rows
        .iter()
        .map(|r| {
            r.s.iter().map(|v| 2.0 * v.abs()).sum::<f32>()
                + 2.0 * r.t.iter().map(|v| v.abs()).sum::<f32>()
                + r.c.abs()
                + r.wsum
                    * r.bbar.abs()
                    * (r.qbar.iter().map(|v| v.abs()).sum::<f32>() + r.bbar.abs())
        })
        .sum()
}

fn compare_on(
    data_seed: u64,
    rotation: RotationMode,
    fitness_mode: FitnessMode,
    max_deg: Option<f64>,
    apart: usize,
    min_same_stop: f64,
) {
    let Some(ctx) = common::gpu() else { return };
    let kernel = PsoKernel::new(&ctx).expect("kernel");
    let obs = phase_observations(data_seed);
    let sc = SwarmConfig::default();
    let solver = solve::SolverConfig {
        rotation,
        fitness: fitness_mode,
        swarm: sc,
        refine: true,
        seed: 1,
    };
    let problems: Vec<(u32, fitness::SwarmProblem)> = obs
        .iter()
        .enumerate()
        .map(|(k, o)| (k as u32, fitness::swarm_problem(o, fitness_mode)))
        .collect();
    let gpu = kernel
        .run(&ctx, rotation, &sc, solver.seed, &problems)
        .expect("gpu swarm");
    let mut same_stop = 0;
    let (mut exact_raw, mut worst_self, mut worst_raw) = (0usize, 0.0f32, 0.0f32);
    let mut worst = 0.0f64;
    let mut worst_fit = 0.0f64;
    let mut parted: Vec<(u32, f64, f64)> = Vec::new();
    let rot = |s: &solve::PhaseSolution| {
        let (_, _, rv) = describe_rotation(rotation, &s.params);
        breast_rotation(RotationMode::Unit, &rv)
    };
    for ((k, p), g) in problems.iter().zip(&gpu) {
        let o = &obs[*k as usize];
        let c = pso::solve_phase(rotation, p, &sc, solver.seed, *k);
        same_stop += (c.stop == g.stop) as usize;
        // The raw swarm outputs, before any refinement.
        let dp = c
            .params
            .iter()
            .zip(&g.params)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        let exact =
            dp == 0.0 && c.fitness.to_bits() == g.fitness.to_bits() && c.iterations == g.iterations;
        exact_raw += exact as usize;
        // The GPU's reported fitness is the fitness of the parameters it reports (the CPU's
        // f32 fitness there, within f32 rounding of a sum over markers).
        let at = fitness::fitness_f32(rotation, &g.params, p);
        worst_self =
            worst_self.max((at - g.fitness).abs() / (f32::EPSILON * cancellation_scale(p)));
        worst_raw = worst_raw.max(dp);
        let cs = solve::solve(&solver, *k, o).expect("cpu solution");
        let gs = sonocal::backend::finish_swarm(&solver, *k, o, g);
        let (fc, fg) = (cs.fitness, gs.fitness);
        let e = rotation_angle_between(&rot(&cs), &rot(&gs)).to_degrees();
        if max_deg.is_some_and(|m| e > m) {
            for s in [&cs, &gs] {
                let rms = solve::residual_rms(&solver, s, o);
                assert!(
                    rms <= solve::RESTART_RMS_MM,
                    "phase {k}: an implausible answer (RMS {rms} mm) was kept"
                );
            }
            parted.push((*k, e, (fg - fc) / fc.max(1e-9)));
            continue;
        }
        worst = worst.max(e);
        worst_fit = worst_fit.max((fc - fg).abs() / fc.max(1e-9));
    }
    let frac = same_stop as f64 / problems.len() as f64;
    eprintln!("{rotation:?}/{fitness_mode:?} raw swarm: {exact_raw} of {} phases bit-identical (parameters, fitness, iterations), parameters up to {worst_raw:.2e} apart, GPU fitness within {worst_self:.2} ulps (of the cancelled terms) of its parameters' CPU fitness", problems.len());
    assert!(
        worst_self <= 1.0,
        "the GPU's fitness is {worst_self:.1} ulps of the cancelled terms from its own parameters' CPU fitness"
    );
    // With the same random numbers and the same f32 arithmetic the trajectories are the
    // CPU's until a rounding differs; on lavapipe (no fused multiply-adds) that leaves
    // whole phases bit-identical (measured 5–58 of 90 over the 8-cycle scan). A different
    // update rule, bound handling or random stream leaves none. A hardware GPU may
    // contract to FMAs: reported there.
    if ctx.describe().contains("llvmpipe") {
        assert!(
            exact_raw >= 2,
            "only {exact_raw} of {} raw swarm outputs bit-identical to the CPU's",
            problems.len()
        );
    }
    eprintln!("{rotation:?}/{fitness_mode:?} on {}: same stop rule {:.1}%, worst difference {worst:.2e}°, fitness {worst_fit:.2e} relative; in other minima (phase, °, GPU fitness over CPU's − 1): {parted:?}", ctx.describe(), 100.0 * frac);
    assert!(
        frac >= min_same_stop,
        "same stop rule in only {:.1}% of phases",
        100.0 * frac
    );
    if let Some(max_deg) = max_deg {
        assert!(worst <= max_deg, "solutions differ by {worst}°");
    }
    assert!(
        parted.len() <= apart,
        "{} phases ended in other minima (at most {apart}): {parted:?}",
        parted.len()
    );
}

#[test]
fn pso_close_to_cpu_full_unit() {
    compare(
        RotationMode::Unit,
        FitnessMode::Full,
        Some(REFINED_BAR_DEG),
        0,
    );
}

/// The paper's fitness is multimodal: in this cycle one phase's f32 trajectories part into
/// another minimum (1.08° away, 32 % higher on the GPU); over 8 simulated cycles
/// (`swarm_minima_over_eight_cycles`) at most one a cycle does.
#[test]
fn pso_close_to_cpu_paper_unit() {
    compare(
        RotationMode::Unit,
        FitnessMode::Paper,
        Some(REFINED_BAR_DEG),
        1,
    );
}

/// The paper's rotation (eq. 2–3, not normalised) with the full fitness: the minimum lies
/// in a nearly flat valley of `(θ, axis)`, often on the axis bound; the refinement runs in
/// `(cos θ/2, axis·sin θ/2)` with bound components pinned (src/solve/refine.rs), so nearby
/// starts end on one solution (before: 0.35° apart after 100 crawling iterations).
#[test]
fn pso_close_to_cpu_full_paper_rotation() {
    compare(
        RotationMode::Paper,
        FitnessMode::Full,
        Some(REFINED_BAR_DEG),
        0,
    );
}

#[test]
fn pso_close_to_cpu_paper_paper() {
    compare(
        RotationMode::Paper,
        FitnessMode::Paper,
        Some(REFINED_BAR_DEG),
        1,
    );
}

/// The scan behind the contract (`cargo test --test parity_pso -- --ignored`, ~1 min on
/// lavapipe): 8 simulated cycles × 4 modes × 90 phases; the full fitness agrees within
/// 1e-4° (REFINED_BAR_DEG) in every phase, the paper's parts into another minimum in at most one phase a
/// cycle (measured: one phase of 2 880, cycle 3, unit rotation); the stop rule as
/// [`same_stop_bar`] says.
#[test]
#[ignore]
fn swarm_minima_over_eight_cycles() {
    for data_seed in 1..=8 {
        for (rotation, fitness_mode, apart) in [
            (RotationMode::Unit, FitnessMode::Full, 0),
            (RotationMode::Paper, FitnessMode::Full, 0),
            (RotationMode::Unit, FitnessMode::Paper, 1),
            (RotationMode::Paper, FitnessMode::Paper, 1),
        ] {
            eprint!("cycle seed {data_seed}: ");
            let bar = same_stop_bar(rotation, fitness_mode);
            compare_on(
                data_seed,
                rotation,
                fitness_mode,
                Some(REFINED_BAR_DEG),
                apart,
                bar,
            );
        }
    }
}

/// The README's claim: the swarm for all phases is one submission (the readback copy in
/// the same encoder), on buffers pooled in the kernel — built once for a steady run,
/// grown only for a larger batch, and the same answers from reused buffers.
#[test]
fn swarm_is_one_submission_on_pooled_buffers() {
    let Some(ctx) = common::gpu() else { return };
    let kernel = PsoKernel::new(&ctx).expect("kernel");
    let obs = phase_observations(2);
    let sc = SwarmConfig::default();
    let problems: Vec<(u32, fitness::SwarmProblem)> = obs
        .iter()
        .enumerate()
        .map(|(k, o)| (k as u32, fitness::swarm_problem(o, FitnessMode::Full)))
        .collect();
    let run = |p: &[(u32, fitness::SwarmProblem)]| {
        let before = ctx.submissions();
        let r = kernel
            .run(&ctx, RotationMode::Unit, &sc, 1, p)
            .expect("gpu swarm");
        assert_eq!(
            ctx.submissions() - before,
            1,
            "one submission per swarm call"
        );
        r
    };
    let first = run(&problems);
    assert_eq!(kernel.pools_built(), 1);
    let again = run(&problems);
    let fewer = run(&problems[..10]);
    assert_eq!(
        kernel.pools_built(),
        1,
        "the pool is reused, also for fewer phases"
    );
    let key = |r: &[sonocal::solve::pso::SwarmResult]| format!("{r:?}");
    assert_eq!(key(&first), key(&again), "reused buffers, same answers");
    assert_eq!(key(&first[..10]), key(&fewer));
    let mut more = problems.clone();
    more.extend(problems.iter().map(|(k, p)| (k + 90, *p)));
    run(&more);
    assert_eq!(kernel.pools_built(), 2, "grown once for a larger batch");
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
    assert!(worst <= REFINED_BAR_DEG, "{worst}°");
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
