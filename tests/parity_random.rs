//! The GPU kernels against their CPU twins on random images of random sizes (proptest),
//! under each kernel's contract: FAST and the pyramid bit-exact, the batched kernels that
//! production runs — markers as `src/gpu/markers.rs` states, ORB as `src/gpu/orb` does
//! (the CPU's keypoints, angles and descriptors). One adapter and one set of kernels serve every case.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::sync::OnceLock;

use proptest::prelude::*;
use sonocal::detect::markers::{detect_markers, MarkerParams};
use sonocal::detect::{fast, pyramid};
use sonocal::gpu::fast::FastKernel;
use sonocal::gpu::markers::{MarkerKernel, CENTRE_TOLERANCE_PX};
use sonocal::gpu::orb::OrbKernel;
use sonocal::gpu::pyramid::PyramidKernel;
use sonocal::gpu::GpuContext;
use sonocal::GrayImage;

struct Kernels {
    ctx: GpuContext,
    fast: FastKernel,
    pyramid: PyramidKernel,
    markers: MarkerKernel,
    orb: OrbKernel,
}

fn kernels() -> Option<&'static Kernels> {
    static K: OnceLock<Option<Kernels>> = OnceLock::new();
    K.get_or_init(|| {
        let ctx = common::gpu()?;
        Some(Kernels {
            fast: FastKernel::new(&ctx).expect("fast"),
            pyramid: PyramidKernel::new(&ctx).expect("pyramid"),
            markers: MarkerKernel::new(&ctx).expect("markers"),
            orb: OrbKernel::new(&ctx).expect("orb"),
            ctx,
        })
    })
    .as_ref()
}

/// Speckle, or 3×3 blocks (ties and clean corners), with `streaks` bright vertical bars
/// (then the background is dimmed to a quarter so that the bars pass the threshold).
fn image(w: usize, h: usize, seed: u64, blocky: bool, streaks: usize) -> GrayImage {
    let mut img = common::image(w, h, seed, blocky);
    if streaks > 0 {
        img.data.iter_mut().for_each(|v| *v /= 4);
        common::add_streaks(&mut img, seed, streaks, 30, 180..=255);
    }
    img
}

fn sorted(mut v: Vec<fast::Corner>) -> Vec<fast::Corner> {
    v.sort_by_key(|c| (c.y, c.x));
    v
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn fast_bit_exact_on_random_images(w in 7usize..120, h in 7usize..90, seed in any::<u64>(), blocky in any::<bool>(), t in 5i32..60) {
        let Some(k) = kernels() else { return Ok(()) };
        let img = image(w, h, seed, blocky, 0);
        let gpu = sorted(k.fast.detect_in(&k.ctx, &img, t, (0, 0, w, h)).expect("gpu fast"));
        prop_assert_eq!(gpu, sorted(fast::detect(&img, t, true)));
    }

    #[test]
    fn pyramid_bit_exact_on_random_images(w in 16usize..260, h in 16usize..200, seed in any::<u64>(), blocky in any::<bool>()) {
        let Some(k) = kernels() else { return Ok(()) };
        let img = image(w, h, seed, blocky, 0);
        let gpu = k.pyramid.build(&k.ctx, &img).expect("gpu pyramid");
        let cpu = pyramid::build(&img);
        prop_assert_eq!(gpu.len(), cpu.len());
        for (l, (g, c)) in gpu.iter().zip(&cpu).enumerate() {
            prop_assert_eq!((g.width, g.height), (c.width, c.height), "level {}", l);
            prop_assert!(g.data == c.data, "level {} differs", l);
        }
    }

    #[test]
    fn orb_batch_matches_cpu_on_random_images(w in 32usize..300, h in 32usize..240, seed in any::<u64>(), blocky in any::<bool>(), streaks in 0usize..6, frames in 1usize..4, n in 5usize..300) {
        let Some(k) = kernels() else { return Ok(()) };
        let imgs: Vec<GrayImage> = (0..frames).map(|i| image(w, h, seed.wrapping_add(i as u64), blocky, streaks)).collect();
        let refs: Vec<&GrayImage> = imgs.iter().collect();
        let batch = k.orb.detect_and_compute(&k.ctx, &refs, n).expect("gpu orb");
        prop_assert_eq!(batch.results.len(), frames);
        for (f, img) in imgs.iter().enumerate() {
            common::assert_same_orb(&format!("{w}×{h} frame {f} n={n}"), &batch.results[f], &sonocal::detect::orb::detect_and_compute(img, n));
        }
    }

    #[test]
    fn markers_match_cpu_on_random_images(w in 40usize..200, h in 30usize..150, seed in any::<u64>(), blocky in any::<bool>(), streaks in 0usize..8, frames in 1usize..4) {
        let Some(k) = kernels() else { return Ok(()) };
        let imgs: Vec<GrayImage> = (0..frames).map(|i| image(w, h, seed.wrapping_add(i as u64), blocky, streaks)).collect();
        let refs: Vec<&GrayImage> = imgs.iter().collect();
        let p = MarkerParams::new(1.0, [0.1148, 0.1148], 4);
        let batch = k.markers.detect(&k.ctx, &refs, &p).expect("gpu markers");

        for (f, img) in imgs.iter().enumerate() {
            let cpu = detect_markers(img, &p);
            let gpu = &batch.detections[f];
            prop_assert_eq!(gpu.len(), cpu.len(), "frame {}", f);
            for (a, b) in gpu.iter().zip(&cpu) {
                prop_assert_eq!(a.score.to_bits(), b.score.to_bits());
                prop_assert!((a.u - b.u).abs() <= CENTRE_TOLERANCE_PX && (a.v - b.v).abs() <= CENTRE_TOLERANCE_PX,
                    "frame {}: GPU ({}, {}) CPU ({}, {})", f, a.u, a.v, b.u, b.v);
            }
        }
    }
}
