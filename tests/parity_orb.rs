//! ORB with every kernel on the GPU against the CPU path (which equals OpenCV's golden
//! output): the same keypoint set (octave and position), angles, sizes and descriptors
//! exact, Harris responses within 1e-5 relative (contract in `src/gpu/orb.rs`).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::collections::HashMap;

use sonocal::detect::orb;
use sonocal::gpu::orb::OrbKernels;

#[test]
fn orb_gpu_equals_cpu_on_goldens() {
    let Some(ctx) = common::gpu() else { return };
    let k = OrbKernels::new(&ctx).expect("kernels");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/orb");
    for name in ["speckle_a.png", "speckle_b.png", "plus_fcal12_frame100.png"] {
        let img = sonocal::io::png::read_gray8(&dir.join(name)).expect("golden");
        for n in [10usize, 500] {
            let cpu = orb::detect_and_compute(&img, n);
            let gpu = k.detect_and_compute(&ctx, &img, n).expect("gpu orb");
            assert_eq!(
                gpu.keypoints.len(),
                cpu.keypoints.len(),
                "{name} n={n}: keypoint count"
            );
            let index: HashMap<(u32, u32, u32), usize> = cpu
                .keypoints
                .iter()
                .enumerate()
                .map(|(i, kp)| ((kp.octave, kp.x.to_bits(), kp.y.to_bits()), i))
                .collect();
            for (g, gd) in gpu.keypoints.iter().zip(&gpu.descriptors) {
                let i = *index
                    .get(&(g.octave, g.x.to_bits(), g.y.to_bits()))
                    .unwrap_or_else(|| {
                        panic!("{name} n={n}: GPU keypoint {g:?} not in the CPU set")
                    });
                let c = &cpu.keypoints[i];
                assert_eq!(
                    (g.size.to_bits(), g.angle.to_bits()),
                    (c.size.to_bits(), c.angle.to_bits()),
                    "{name} n={n}: {g:?} vs {c:?}"
                );
                assert!(
                    (g.response - c.response).abs() <= 1e-5 * c.response.abs(),
                    "{name}: response {g:?} vs {c:?}"
                );
                assert_eq!(gd, &cpu.descriptors[i], "{name} n={n}: descriptor of {g:?}");
            }
        }
    }
}
