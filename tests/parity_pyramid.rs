//! The pyramid on the GPU against the CPU twin: every level bit-exact.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use sonocal::detect::pyramid;
use sonocal::gpu::pyramid::PyramidKernel;
use sonocal::GrayImage;

#[test]
fn pyramid_bit_exact_vs_cpu() {
    let Some(ctx) = common::gpu() else { return };
    let k = PyramidKernel::new(&ctx).expect("kernel");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/orb");
    let mut images: Vec<(String, GrayImage)> = ["speckle_a.png", "plus_fcal12_frame100.png"]
        .iter()
        .map(|n| {
            (
                n.to_string(),
                sonocal::io::png::read_gray8(&dir.join(n)).expect("golden"),
            )
        })
        .collect();
    let mut r = sonocal::rng::SplitMix64::new(5);
    for (w, h) in [(37, 23), (641, 479)] {
        images.push((
            format!("random {w}×{h}"),
            GrayImage {
                width: w,
                height: h,
                data: (0..w * h).map(|_| (r.next_u64() >> 56) as u8).collect(),
            },
        ));
    }
    for (name, img) in images {
        let gpu = k.build(&ctx, &img).expect("gpu pyramid");
        let cpu = pyramid::build(&img);
        for (l, (g, c)) in gpu.iter().zip(&cpu).enumerate() {
            assert_eq!(
                (g.width, g.height),
                (c.width, c.height),
                "{name} level {l} size"
            );
            let first = g.data.iter().zip(&c.data).position(|(a, b)| a != b);
            assert!(
                first.is_none(),
                "{name} level {l}: first mismatch at pixel {first:?}"
            );
        }
    }
}
