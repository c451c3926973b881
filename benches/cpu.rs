//! CPU kernels and the per-cycle work, on fixed fixtures. Run on one core for the
//! README's numbers: `taskset -c 0 cargo bench --bench cpu`.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

use sonocal::calibrate::{
    assign_identities, detect_frames, observations, recalibrate, solve_phases, Backend,
    CalibrationConfig, PhaseResult,
};
use sonocal::detect::markers::{detect_markers, MarkerParams};
use sonocal::detect::{fast, orb, pyramid};
use sonocal::estimate::EstimateMode;
use sonocal::io::dataset::load_frame;
use sonocal::rng::fold_seed;
use sonocal::sim::{simulate, Fidelity, SimConfig};
use sonocal::solve::{fitness, pso, refine, SwarmConfig};

fn golden() -> sonocal::GrayImage {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/orb/speckle_a.png");
    sonocal::io::png::read_gray8(&p).expect("golden image")
}

fn detection(c: &mut Criterion) {
    let img = golden();
    let mut g = c.benchmark_group("detect_640x480");
    g.throughput(Throughput::Elements(1));
    for n in [10usize, 500] {
        g.bench_with_input(BenchmarkId::new("orb", n), &n, |b, &n| {
            b.iter(|| orb::detect_and_compute(black_box(&img), n))
        });
    }
    g.bench_function("fast_t20_nms", |b| {
        b.iter(|| fast::detect(black_box(&img), 20, true))
    });
    g.bench_function("pyramid", |b| b.iter(|| pyramid::build(black_box(&img))));
    let ds = simulate(&SimConfig::new(Fidelity::Realistic, 1, 1), &|| {});
    let frame = load_frame(&ds, &ds.frames[0]).expect("frame");
    let p = MarkerParams::new(1.0, ds.meta.image.mm_per_px, 4);
    g.bench_function("markers", |b| {
        b.iter(|| detect_markers(black_box(frame.as_ref()), &p))
    });
    g.finish();
}

fn solver(c: &mut Criterion) {
    let ds = simulate(&SimConfig::new(Fidelity::Realistic, 1, 2), &|| {});
    let cfg = CalibrationConfig::default();
    let dets = detect_frames(&ds, &cfg, &|| {}).expect("detections");
    let frames =
        assign_identities(&ds, &dets, sonocal::detect::markers::Detector::Markers).expect("frames");
    let phases: Vec<PhaseResult> = solve_phases(&ds, &frames, &cfg, &|| {});
    let obs: Vec<_> = phases
        .iter()
        .map(|p| observations(&ds, &frames, p.frames))
        .collect();
    let swarm_markers: Vec<_> = obs
        .iter()
        .map(|o| fitness::swarm_problem(o, cfg.fitness))
        .collect();
    let sc = SwarmConfig::default();
    let seed = fold_seed(cfg.seed);

    let mut g = c.benchmark_group("solve_90_phases");
    g.throughput(Throughput::Elements(90));
    g.bench_function("swarm", |b| {
        b.iter(|| {
            for (k, m) in swarm_markers.iter().enumerate() {
                black_box(pso::solve_phase(cfg.rotation, m, &sc, seed, k as u32));
            }
        })
    });
    let starts: Vec<Vec<f64>> = phases
        .iter()
        .map(|p| p.solution.as_ref().expect("solved").params.clone())
        .collect();
    g.bench_function("refine", |b| {
        b.iter(|| {
            for (o, s) in obs.iter().zip(&starts) {
                // Start a little off the optimum, as the swarm leaves it.
                let p: Vec<f64> = s.iter().map(|x| x + 1e-3).collect();
                black_box(refine::refine(cfg.rotation, cfg.fitness, &p, o));
            }
        })
    });
    g.finish();
}

/// One whole recalibration: a cycle's 180 frames detected, 90 phases solved and refined;
/// then the same with the shared parameters (offset, lag) estimated and applied.
fn cycle(c: &mut Criterion) {
    let ds = sonocal::bench::fixture(1);
    let mut g = c.benchmark_group("cycle");
    g.throughput(Throughput::Elements(ds.frames.len() as u64));
    g.sample_size(10);
    for (name, estimate) in [
        ("cpu", EstimateMode::None),
        ("cpu_estimate", EstimateMode::Auto),
    ] {
        let cfg = CalibrationConfig {
            estimate,
            ..CalibrationConfig::default()
        };
        g.bench_function(name, |b| {
            b.iter(|| black_box(recalibrate(&ds, &cfg, Backend::Cpu).expect("cycle")))
        });
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(3));
    targets = detection, solver, cycle
}
criterion_main!(benches);
