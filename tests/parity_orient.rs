//! Orientation on the GPU against the CPU twin: integer moments exact, the angle within
//! 1e-3° (contract in `src/gpu/orient.rs`).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use sonocal::detect::{fast, orb};
use sonocal::gpu::orient::OrientKernel;

#[test]
fn orient_close_to_cpu() {
    let Some(ctx) = common::gpu() else { return };
    let k = OrientKernel::new(&ctx).expect("kernel");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/orb");
    for name in ["speckle_a.png", "speckle_b.png", "plus_fcal12_frame100.png"] {
        let img = sonocal::io::png::read_gray8(&dir.join(name)).expect("golden");
        let pts: Vec<(u32, u32)> =
            fast::detect_in(&img, 20, true, (30, 30, img.width - 30, img.height - 30))
                .iter()
                .filter(|c| c.x >= 31 && c.y >= 31)
                .map(|c| (c.x, c.y))
                .collect();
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
    }
    assert!(k
        .angles(&ctx, &sonocal::GrayImage::new(40, 40), &[(10, 20)])
        .is_err());
}
