//! Marker detection on the GPU against the CPU twin (contract in `src/gpu/markers.rs`):
//! the same detections in the same order, scores bit-identical, centres within
//! `CENTRE_TOLERANCE_PX`; on simulated cycles, real ultrasound, random images, odd sizes
//! and a frame that overflows the candidate slots.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::random;

use sonocal::detect::markers::{detect_markers, peak_limit, streak_peaks, MarkerParams};
use sonocal::gpu::markers::{MarkerBatch, MarkerKernel, CENTRE_TOLERANCE_PX, MAX_OUT};
use sonocal::gpu::GpuContext;
use sonocal::GrayImage;

/// Random speckle with bright vertical streaks dropped in: many candidates, some ties.
fn streaky(w: usize, h: usize, seed: u64, streaks: usize) -> GrayImage {
    let mut img = random(w, h, seed);
    common::add_streaks(&mut img, seed, streaks, 40, 255..=255);
    img
}

/// Returns the largest centre difference seen.
fn check(name: &str, frames: &[&GrayImage], p: &MarkerParams, gpu: &MarkerBatch) -> f64 {
    assert_eq!(
        gpu.detections.len(),
        frames.len(),
        "{name}: one result per frame"
    );
    let mut worst = 0f64;
    for (f, img) in frames.iter().enumerate() {
        let cpu = detect_markers(*img, p);
        let g = &gpu.detections[f];
        assert_eq!(
            g.len(),
            cpu.len(),
            "{name} frame {f}: GPU {g:?}\nCPU {cpu:?}"
        );
        if !gpu.on_cpu.contains(&f) {
            let peaks: Vec<(u32, u32)> = streak_peaks(*img, p, peak_limit(p.max_markers))
                .iter()
                .map(|q| (q.x as u32, q.y as u32))
                .collect();
            for pk in &gpu.peaks[f] {
                assert!(
                    peaks.contains(pk),
                    "{name} frame {f}: GPU peak {pk:?} not among the CPU's {peaks:?}"
                );
            }
        }
        for (k, (a, b)) in g.iter().zip(&cpu).enumerate() {
            assert_eq!(
                a.score.to_bits(),
                b.score.to_bits(),
                "{name} frame {f} marker {k}: score"
            );
            let d = (a.u - b.u).abs().max((a.v - b.v).abs());
            assert!(
                d <= CENTRE_TOLERANCE_PX,
                "{name} frame {f} marker {k}: GPU ({}, {}) CPU ({}, {}), {d} px apart",
                a.u,
                a.v,
                b.u,
                b.v
            );
            worst = worst.max(d);
        }
    }
    worst
}

fn run(k: &MarkerKernel, ctx: &GpuContext, frames: &[&GrayImage], p: &MarkerParams) -> MarkerBatch {
    k.detect(ctx, frames, p).expect("gpu markers")
}

/// Every `step`-th frame of a simulated dataset, decoded.
fn dataset_frames(ds: &sonocal::Dataset, step: usize) -> Vec<std::sync::Arc<GrayImage>> {
    ds.frames
        .iter()
        .step_by(step)
        .map(|f| sonocal::io::dataset::load_frame(ds, f).expect("frame"))
        .collect()
}

/// [`check`], printed: the detections found and the largest centre difference.
fn checked(name: &str, frames: &[&GrayImage], p: &MarkerParams, gpu: &MarkerBatch) -> usize {
    let worst = check(name, frames, p, gpu);
    let found: usize = gpu.detections.iter().map(Vec::len).sum();
    eprintln!(
        "{name}: {} frames, {found} detections, largest centre difference {worst:.2e} px",
        frames.len()
    );
    found
}

#[test]
fn markers_equal_cpu_on_a_simulated_cycle() {
    let Some(ctx) = common::gpu() else { return };
    let k = MarkerKernel::new(&ctx).expect("kernel");
    let ds = sonocal::sim::simulate(
        &sonocal::sim::SimConfig::new(sonocal::sim::Fidelity::Realistic, 1, 4),
        &|| {},
    );
    let imgs = dataset_frames(&ds, 1);
    let frames: Vec<&GrayImage> = imgs.iter().map(|a| a.as_ref()).collect();
    let p = MarkerParams::new(1.0, ds.meta.image.mm_per_px, 4);
    let before = ctx.submissions();
    let batch = run(&k, &ctx, &frames, &p);
    assert_eq!(
        ctx.submissions() - before,
        1,
        "a cycle's {} frames in one submission (README)",
        frames.len()
    );
    assert!(
        batch.on_cpu.is_empty(),
        "no simulated frame overflows: {:?}",
        batch.on_cpu
    );
    let found = checked("simulated", &frames, &p, &batch);
    assert!(
        found >= 3 * frames.len(),
        "the simulated frames show their markers"
    );
    // The pool is reused: a second run gives the same answer.
    let again = run(&k, &ctx, &frames, &p);
    assert_eq!(
        format!("{:?}", again.detections),
        format!("{:?}", batch.detections)
    );
}

/// Real tissue below the skin (member 146 on the PLUS spine phantom: clipped echoes
/// running into a saturated band, plateaus with no trailing edge, dozens of tissue
/// streaks a frame): the twin makes the CPU's decisions there too.
#[test]
fn markers_equal_cpu_on_real_tissue() {
    let Some(ctx) = common::gpu() else { return };
    let k = MarkerKernel::new(&ctx).expect("kernel");
    let tissue = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/plus-tissue/SpinePhantom.igs.mha");
    let mut cfg = sonocal::sim::Scenario::Random.config(sonocal::sim::Fidelity::Realistic, 1, 146);
    cfg.ultrasound.tissue = Some(std::sync::Arc::new(
        sonocal::io::recordings::read_tissue(&tissue).expect("tissue"),
    ));
    let ds = sonocal::sim::simulate(&cfg, &|| {});
    let imgs = dataset_frames(&ds, 6);
    let frames: Vec<&GrayImage> = imgs.iter().map(|a| a.as_ref()).collect();
    let p = MarkerParams::of(&ds.meta, 4);
    let batch = run(&k, &ctx, &frames, &p);
    let found = checked("tissue", &frames, &p, &batch);
    assert!(
        found >= 4 * frames.len(),
        "the tissue frames show candidates"
    );
}

#[test]
fn markers_equal_cpu_on_real_random_and_odd_frames() {
    let Some(ctx) = common::gpu() else { return };
    let k = MarkerKernel::new(&ctx).expect("kernel");
    let p = MarkerParams::new(1.0, [0.1148, 0.1148], 8);
    // Real ultrasound (PLUS fCal recording, 820×616) and the speckle goldens.
    // Each case's least number of detections, so that agreeing on nothing cannot pass:
    // the PLUS frame's wire dots, the streaks dropped into the random frames.
    let found = |b: &MarkerBatch| b.detections.iter().map(Vec::len).min().unwrap_or(0);
    for (name, least) in [
        ("plus_fcal12_frame100.png", 8),
        ("speckle_a.png", 1),
        ("speckle_b.png", 1),
    ] {
        let img = common::golden(name);
        let b = run(&k, &ctx, &[&img], &p);
        check(name, &[&img], &p, &b);
        eprintln!("{name}: {} detections", found(&b));
        assert!(found(&b) >= least, "{name}: {} detections", found(&b));
    }
    // Odd sizes (37×23 is too small for the boxes: no detections on either side).
    for (w, h, seed, least) in [
        (37, 23, 1, 0),
        (641, 479, 2, 1),
        (83, 61, 3, 1),
        (200, 97, 4, 1),
    ] {
        let imgs: Vec<GrayImage> = (0..3).map(|i| streaky(w, h, seed * 10 + i, 6)).collect();
        let frames: Vec<&GrayImage> = imgs.iter().collect();
        let b = run(&k, &ctx, &frames, &p);
        check(&format!("{w}×{h}"), &frames, &p, &b);
        eprintln!("{w}×{h}: at least {} detections a frame", found(&b));
        assert!(found(&b) >= least, "{w}×{h}: {} detections", found(&b));
    }
    // A batch with more frames than one chunk holds is not needed for correctness here,
    // but different batch shapes must rebuild the pool.
    let a = streaky(120, 90, 9, 4);
    let b = run(&k, &ctx, &[&a], &p);
    check("after resize", &[&a], &p, &b);
    assert!(found(&b) >= 1, "after resize: nothing detected");
}

#[test]
fn a_frame_with_too_many_candidates_runs_on_the_cpu() {
    let Some(ctx) = common::gpu() else { return };
    let k = MarkerKernel::new(&ctx).expect("kernel");
    let p = MarkerParams::new(1.0, [0.1148, 0.1148], 4);
    // A grid of short bright bars (9 × 2 px, every 24 × 8 px) on a flat background: the
    // median and MAD come from the background, and every bar has pixels whose centre box
    // is brighter than its flanks and the box above: more candidates than the slots.
    let (w, h) = (640usize, 480usize);
    let bars = GrayImage {
        width: w,
        height: h,
        data: (0..w * h)
            .map(|i| {
                if (i % w) % 24 < 9 && (i / w) % 8 < 2 {
                    250
                } else {
                    5
                }
            })
            .collect(),
    };
    let normal = streaky(w, h, 5, 5);
    let frames = [&normal, &bars, &normal];
    {
        use sonocal::detect::markers::*;
        let b = StreakBoxes::of(&p);
        let resp = streak_response(&bars, &b);
        let thr =
            threshold_from_histogram(&response_histogram(&resp, b.denominator()), p.min_contrast)
                * b.denominator();
        let n = resp.iter().filter(|&&r| r > thr).count();
        assert!(
            n > sonocal::gpu::markers::CANDIDATE_SLOTS as usize,
            "the bars give only {n} candidates"
        );
    }
    let batch = run(&k, &ctx, &frames, &p);
    assert_eq!(
        batch.on_cpu,
        vec![1],
        "the barred frame overflows, the others do not"
    );
    check("overflow", &frames, &p, &batch);
}

#[test]
fn a_batch_of_mixed_sizes_is_refused() {
    let Some(ctx) = common::gpu() else { return };
    let k = MarkerKernel::new(&ctx).expect("kernel");
    let p = MarkerParams::new(1.0, [0.1148, 0.1148], 4);
    let (a, b) = (random(100, 80, 1), random(101, 80, 2));
    let e = k.detect(&ctx, &[&a, &b], &p).unwrap_err().to_string();
    assert!(e.contains("frame 1 is 101×80"), "{e}");
    let over = MarkerParams::new(1.0, [0.1148, 0.1148], MAX_OUT + 1);
    let e = k.detect(&ctx, &[&a], &over).unwrap_err().to_string();
    assert!(e.contains(&format!("at most {MAX_OUT} markers")), "{e}");
}

/// A frame beyond the adapter's storage binding limit is refused with a message naming the
/// limit (the calibration then detects it on the CPU). The device is opened with its
/// bindings held to 128 MiB (lavapipe's own limit, WebGPU's default) so that the frame
/// that crosses it can be built on any adapter.
#[test]
fn a_frame_beyond_the_binding_limit_is_refused() {
    let Some(ctx) = common::gpu_with_binding_limit(128 << 20) else {
        return;
    };
    let limit = ctx
        .limits
        .max_storage_buffer_binding_size
        .min(ctx.limits.max_buffer_size);
    assert!(limit <= 128 << 20, "the cap was not applied: {limit}");
    // Square, with 4 B of response per pixel just over the limit.
    let side = (((limit / 4) as f64).sqrt().ceil() as usize) + 1;
    let big = GrayImage {
        width: side,
        height: side,
        data: vec![0; side * side],
    };
    let k = MarkerKernel::new(&ctx).expect("kernel");
    let p = MarkerParams::new(1.0, [0.1148, 0.1148], 4);
    let e = k.detect(&ctx, &[&big], &p).unwrap_err().to_string();
    assert!(
        e.contains("storage binding limit") && e.contains(&limit.to_string()),
        "{e}"
    );
    let orb = sonocal::gpu::orb::OrbKernel::new(&ctx).expect("orb");
    let e = orb
        .detect_and_compute(&ctx, &[&big], 10)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("storage binding limit") && e.contains(&limit.to_string()),
        "{e}"
    );
}
