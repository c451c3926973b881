//! Orientation on the GPU against the CPU twin: integer moments exact, the angle within
//! 1e-3° (contract in `src/gpu/orient.rs`: a hardware GPU may fuse multiply-adds in
//! fastAtan2), and bit-identical on lavapipe, as the README says.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use sonocal::detect::orb;
use sonocal::gpu::orient::OrientKernel;

#[test]
fn orient_close_to_cpu() {
    let Some(ctx) = common::gpu() else { return };
    let k = OrientKernel::new(&ctx).expect("kernel");
    for name in ["speckle_a.png", "speckle_b.png", "plus_fcal12_frame100.png"] {
        let img = common::golden(name);
        let pts = common::orb_candidates(&img);
        let gpu = k.angles(&ctx, &img, &pts).expect("gpu orient");
        let mut exact = 0;
        for (&(x, y), g) in pts.iter().zip(&gpu) {
            let c = orb::ic_angle(&img, x as usize, y as usize);
            exact += (c.to_bits() == g.to_bits()) as usize;
            // Angles wrap at 360.
            let d = (c - g).abs().min(360.0 - (c - g).abs());
            assert!(d <= 1e-3, "{name} ({x}, {y}): CPU {c} GPU {g}");
        }
        eprintln!("{name}: {} points, {exact} bit-identical", pts.len());
        assert!(!pts.is_empty(), "{name}: no candidate points");
        if ctx.describe().contains("llvmpipe") {
            assert_eq!(exact, pts.len(), "{name}: not bit-identical on lavapipe");
        }
    }
    assert!(k
        .angles(&ctx, &sonocal::GrayImage::new(40, 40), &[(10, 20)])
        .is_err());
}
