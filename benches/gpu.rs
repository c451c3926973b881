//! The GPU kernels on the same fixtures as `benches/cpu.rs`, on the default adapter
//! (lavapipe on a machine without a GPU: a CPU, say so when quoting). Skips with a
//! notice when there is no adapter. `cargo bench --bench gpu`.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};

use sonocal::calibrate::{
    assign_identities, detect_frames, observations, recalibrate, solve_phases, Backend,
    CalibrationConfig, GpuKernels,
};
use sonocal::detect::markers::MarkerParams;
use sonocal::gpu::pso::PsoKernel;
use sonocal::gpu::GpuContext;
use sonocal::rng::fold_seed;
use sonocal::sim::{simulate, Fidelity, SimConfig};
use sonocal::solve::{fitness, SwarmConfig};

fn gpu(c: &mut Criterion) {
    let ctx = match GpuContext::new() {
        Ok(ctx) => ctx,
        Err(e) => {
            eprintln!("skipping GPU benches: {e}");
            return;
        }
    };
    eprintln!("adapter: {}", ctx.describe());
    let kernel = PsoKernel::new(&ctx).expect("kernel");
    let ds = simulate(&SimConfig::new(Fidelity::Realistic, 1, 2), &|| {});
    let cfg = CalibrationConfig::default();
    let frames = assign_identities(
        &ds,
        &detect_frames(&ds, &cfg, &|| {}).expect("detect"),
        cfg.detector,
    )
    .expect("ids");
    let phases = solve_phases(&ds, &frames, &cfg, &|| {});
    let problems: Vec<_> = phases
        .iter()
        .enumerate()
        .map(|(k, p)| {
            (
                k as u32,
                fitness::swarm_problem(&observations(&ds, &frames, p.frames), cfg.fitness),
            )
        })
        .collect();
    let sc = SwarmConfig::default();
    let seed = fold_seed(cfg.seed);

    let mut g = c.benchmark_group("gpu_solve_90_phases");
    g.throughput(Throughput::Elements(90));
    g.sample_size(10);
    g.bench_function("swarm", |b| {
        b.iter(|| {
            black_box(
                kernel
                    .run(&ctx, cfg.rotation, &sc, seed, &problems)
                    .expect("run"),
            )
        })
    });
    g.finish();

    let img = sonocal::io::png::read_gray8(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/orb/speckle_a.png"),
    )
    .expect("golden");
    let fast = sonocal::gpu::fast::FastKernel::new(&ctx).expect("fast kernel");
    let mut g = c.benchmark_group("gpu_detect_640x480");
    g.throughput(Throughput::Elements(1));
    g.sample_size(10);
    g.bench_function("fast_t20_nms", |b| {
        b.iter(|| {
            black_box(
                fast.detect_in(&ctx, &img, 20, (0, 0, 640, 480))
                    .expect("fast"),
            )
        })
    });
    g.finish();

    // A cycle's 180 frames through the marker kernel, and the whole recalibration.
    let kernels = GpuKernels::new(&ctx).expect("kernels");
    let cycle_ds = sonocal::bench::fixture(1);
    let imgs: Vec<_> = cycle_ds
        .frames
        .iter()
        .map(|f| sonocal::io::dataset::load_frame(&cycle_ds, f).expect("frame"))
        .collect();
    let refs: Vec<&sonocal::GrayImage> = imgs.iter().map(|a| a.as_ref()).collect();
    let mp = MarkerParams::new(1.0, cycle_ds.meta.image.mm_per_px, 4);
    let mut g = c.benchmark_group("gpu_cycle");
    g.throughput(Throughput::Elements(refs.len() as u64));
    g.sample_size(10);
    g.bench_function("markers", |b| {
        b.iter(|| black_box(kernels.markers.detect(&ctx, &refs, &mp).expect("markers")))
    });
    let backend = Backend::Gpu {
        ctx: &ctx,
        kernels: &kernels,
    };
    g.bench_function("recalibrate", |b| {
        b.iter(|| black_box(recalibrate(&cycle_ds, &cfg, backend).expect("cycle")))
    });
    g.finish();

    let mut g = c.benchmark_group("gpu_overhead");
    g.bench_function("empty_submission", |b| {
        b.iter(|| {
            let enc = ctx.device.create_command_encoder(&Default::default());
            ctx.queue.submit([enc.finish()]);
            ctx.wait().expect("wait");
        })
    });
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().measurement_time(std::time::Duration::from_secs(5));
    targets = gpu
}
criterion_main!(benches);
