//! FAST on the GPU against the CPU twin (contract in `src/gpu/fast.rs`): corner sets and
//! scores bit-exact, on the OpenCV golden images, simulated frames, random images and odd
//! sizes.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::random;

use sonocal::detect::fast::{detect, detect_in, Corner};
use sonocal::gpu::fast::FastKernel;
use sonocal::GrayImage;

fn sorted(mut v: Vec<Corner>) -> Vec<Corner> {
    v.sort_by_key(|c| (c.y, c.x));
    v
}

fn check(k: &FastKernel, ctx: &sonocal::gpu::GpuContext, name: &str, img: &GrayImage, t: i32) {
    let all = (0, 0, img.width, img.height);
    let gpu = sorted(k.detect_in(ctx, img, t, all).expect("gpu fast"));
    let cpu = sorted(detect(img, t, true));
    let first = gpu.iter().zip(&cpu).position(|(a, b)| a != b);
    assert!(
        gpu == cpu,
        "{name} t={t}: GPU {} corners, CPU {}; first difference at sorted index {first:?}",
        gpu.len(),
        cpu.len()
    );
    // ORB's inner rectangle too.
    let e = 30;
    let rect = (
        e,
        e,
        img.width.saturating_sub(e),
        img.height.saturating_sub(e),
    );
    assert_eq!(
        sorted(k.detect_in(ctx, img, t, rect).expect("gpu")),
        sorted(detect_in(img, t, true, rect)),
        "{name} inner"
    );
}

#[test]
fn fast_bit_exact_vs_cpu() {
    let Some(ctx) = common::gpu() else { return };
    let k = FastKernel::new(&ctx).expect("kernel");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/orb");
    for name in ["speckle_a.png", "speckle_b.png", "plus_fcal12_frame100.png"] {
        let img = sonocal::io::png::read_gray8(&dir.join(name)).expect("golden");
        check(&k, &ctx, name, &img, 20);
    }
    let ds = sonocal::sim::simulate(
        &sonocal::sim::SimConfig::new(sonocal::sim::Fidelity::Realistic, 1, 3),
        &|| {},
    );
    let frame = sonocal::io::dataset::load_frame(&ds, &ds.frames[7]).expect("frame");
    check(&k, &ctx, "simulated", &frame, 20);
    for (w, h, seed) in [(37, 23, 1), (641, 479, 2), (7, 7, 3), (64, 9, 4)] {
        for t in [5, 20, 60] {
            check(&k, &ctx, &format!("random {w}×{h}"), &random(w, h, seed), t);
        }
    }
}
