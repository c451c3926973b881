//! ORB with every kernel on the GPU against the CPU path (which equals OpenCV's golden
//! output): the same keypoints in the same order (octave and position), angles, sizes and
//! descriptors exact, Harris responses within 1e-5 relative (contract in
//! `src/gpu/orb/`).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use sonocal::detect::orb;
use sonocal::gpu::orb::OrbKernel;

use common::assert_same_orb as assert_same;

/// The batched path (two submissions for a whole batch) on the goldens, one at a time and
/// all three sizes' frames together with a simulated cycle's frames.
#[test]
fn orb_batch_equals_cpu() {
    let Some(ctx) = common::gpu() else { return };
    let k = OrbKernel::new(&ctx).expect("kernels");
    for name in ["speckle_a.png", "speckle_b.png", "plus_fcal12_frame100.png"] {
        let img = common::golden(name);
        for n in [10usize, 500] {
            let b = k
                .detect_and_compute(&ctx, &[&img], n)
                .expect("gpu orb batch");
            assert!(b.on_cpu.is_empty(), "{name} n={n}: overflowed");
            // Same order as the CPU, too.
            let cpu = orb::detect_and_compute(&img, n);
            assert_same(&format!("{name} n={n}"), &b.results[0], &cpu);
            let order: Vec<_> = b.results[0]
                .keypoints
                .iter()
                .map(|p| (p.octave, p.x.to_bits(), p.y.to_bits()))
                .collect();
            let want: Vec<_> = cpu
                .keypoints
                .iter()
                .map(|p| (p.octave, p.x.to_bits(), p.y.to_bits()))
                .collect();
            assert_eq!(order, want, "{name} n={n}: order");
        }
    }
    let ds = sonocal::sim::simulate(
        &sonocal::sim::SimConfig::new(sonocal::sim::Fidelity::Realistic, 1, 8),
        &|| {},
    );
    let imgs: Vec<_> = ds.frames[..24]
        .iter()
        .map(|f| sonocal::io::dataset::load_frame(&ds, f).expect("frame"))
        .collect();
    let frames: Vec<&sonocal::GrayImage> = imgs.iter().map(|a| a.as_ref()).collect();
    for n in [10usize, 500] {
        let b = k
            .detect_and_compute(&ctx, &frames, n)
            .expect("gpu orb batch");
        for (f, (g, img)) in b.results.iter().zip(&frames).enumerate() {
            assert_same(
                &format!("simulated frame {f} n={n}"),
                g,
                &orb::detect_and_compute(img, n),
            );
        }
    }
    // Odd sizes: 37×23 has no level large enough (nothing on either side), 641×479 does.
    let mut r = sonocal::rng::SplitMix64::new(3);
    for (w, h) in [(37usize, 23usize), (641, 479)] {
        let img = sonocal::GrayImage {
            width: w,
            height: h,
            data: (0..w * h).map(|_| (r.next_u64() >> 56) as u8).collect(),
        };
        let b = k
            .detect_and_compute(&ctx, &[&img, &img], 50)
            .expect("odd size");
        for g in &b.results {
            assert_same(
                &format!("random {w}×{h}"),
                g,
                &orb::detect_and_compute(&img, 50),
            );
        }
    }
}

/// `calibrate --detector orb --backend gpu`: the paper's extraction on GPU ORB gives the
/// CPU's highlights (positions exact; summed responses within the Harris tolerance).
#[test]
fn paper_extraction_on_gpu_equals_cpu() {
    let Some(ctx) = common::gpu() else { return };
    let kernels = sonocal::calibrate::GpuKernels::new(&ctx).expect("kernels");
    let ds = sonocal::sim::simulate(
        &sonocal::sim::SimConfig::new(sonocal::sim::Fidelity::Realistic, 1, 9),
        &|| {},
    );
    let cfg = sonocal::calibrate::CalibrationConfig::paper();
    let backend = sonocal::calibrate::Backend::Gpu {
        ctx: &ctx,
        kernels: &kernels,
    };
    let gpu = sonocal::calibrate::detect_frames_on(&ds, &cfg, backend, &|| {}).expect("gpu");
    assert_eq!(gpu.backend.stages, vec!["orb"]);
    assert!(gpu.backend.fallback.is_none(), "{:?}", gpu.backend.fallback);
    let cpu = sonocal::calibrate::detect_frames(&ds, &cfg, &|| {}).expect("cpu");
    let key = |d: &sonocal::detect::markers::Detection| (d.u.to_bits(), d.v.to_bits());
    let mut found = 0;
    for (f, (g, c)) in gpu.frames.iter().zip(&cpu).enumerate() {
        let (mut g, mut c) = (g.clone(), c.clone());
        g.sort_by_key(key);
        c.sort_by_key(key);
        assert_eq!(g.len(), c.len(), "frame {f}");
        for (a, b) in g.iter().zip(&c) {
            assert_eq!(key(a), key(b), "frame {f}: {a:?} vs {b:?}");
            assert!(
                (a.score - b.score).abs() <= 1e-4 * b.score.abs(),
                "frame {f}: {a:?} vs {b:?}"
            );
        }
        found += g.len();
    }
    assert!(found > ds.frames.len(), "the extraction finds highlights");
}
