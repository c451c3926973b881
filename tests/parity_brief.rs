//! BRIEF on the GPU against the CPU twin: for the same keypoints, descriptors bit-exact
//! on the OpenCV golden images (contract in `src/gpu/brief.rs`).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use sonocal::detect::{orb, pyramid};
use sonocal::gpu::brief::{BriefKernel, GpuBriefPoint};

#[test]
fn brief_bit_exact_vs_cpu() {
    let Some(ctx) = common::gpu() else { return };
    let k = BriefKernel::new(&ctx).expect("kernel");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/orb");
    for name in ["speckle_a.png", "speckle_b.png", "plus_fcal12_frame100.png"] {
        let img = sonocal::io::png::read_gray8(&dir.join(name)).expect("golden");
        let levels = pyramid::build(&img);
        let cpu = orb::detect_and_compute(&img, 500);
        let mut checked = 0;
        for (l, level) in levels.iter().enumerate() {
            let idx: Vec<usize> = (0..cpu.keypoints.len())
                .filter(|&i| cpu.keypoints[i].octave as usize == l)
                .collect();
            let pts: Vec<GpuBriefPoint> = idx
                .iter()
                .map(|&i| GpuBriefPoint::of(&cpu.keypoints[i]))
                .collect();
            let gpu = k.describe(&ctx, level, &pts).expect("gpu brief");
            for (&i, g) in idx.iter().zip(&gpu) {
                assert_eq!(
                    g, &cpu.descriptors[i],
                    "{name} keypoint {i} (level {l}): descriptors differ"
                );
                checked += 1;
            }
        }
        assert_eq!(checked, cpu.keypoints.len());
        eprintln!("{name}: {checked} descriptors bit-exact");
    }
}
