//! Harris on the GPU against the CPU twin: the integer sums exact, the f32 formula within
//! a relative 1e-5 (contract in `src/gpu/harris.rs`).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use sonocal::detect::orb;
use sonocal::gpu::harris::HarrisKernel;

#[test]
fn harris_close_to_cpu() {
    let Some(ctx) = common::gpu() else { return };
    let k = HarrisKernel::new(&ctx).expect("kernel");
    for name in ["speckle_a.png", "plus_fcal12_frame100.png"] {
        let img = common::golden(name);
        let pts = common::orb_candidates(&img);
        assert!(pts.len() > 20, "{name}: {} points", pts.len());
        let gpu = k.responses(&ctx, &img, &pts).expect("gpu harris");
        let mut exact = 0;
        for (&(x, y), g) in pts.iter().zip(&gpu) {
            let c = orb::harris_response(&img, x as usize, y as usize);
            exact += (c.to_bits() == g.to_bits()) as usize;
            let tol = 1e-5 * c.abs().max(1e-12);
            assert!(
                (c - g).abs() <= tol,
                "{name} ({x}, {y}): CPU {c:e} GPU {g:e}"
            );
        }
        eprintln!("{name}: {} points, {exact} bit-identical", pts.len());
    }
    // A point too close to the edge is refused, not read out of bounds.
    let img = sonocal::GrayImage::new(20, 20);
    assert!(k.responses(&ctx, &img, &[(2, 10)]).is_err());
}
