#![allow(clippy::panic)]

//! Shared by the GPU tests: the adapter, or a skip notice (a failure when
//! `SONOCAL_REQUIRE_GPU=1`, as in CI).

use sonocal::gpu::GpuContext;

pub fn gpu() -> Option<GpuContext> {
    match GpuContext::new() {
        Ok(ctx) => {
            eprintln!("GPU test on {}", ctx.describe());
            Some(ctx)
        }
        Err(e) => {
            if std::env::var("SONOCAL_REQUIRE_GPU").is_ok_and(|v| v == "1") {
                panic!("SONOCAL_REQUIRE_GPU=1 but {e}");
            }
            eprintln!("skipping GPU test: {e}");
            None
        }
    }
}

/// One of the OpenCV golden images in tests/data/orb.
#[allow(dead_code)]
pub fn golden(name: &str) -> sonocal::GrayImage {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/orb");
    sonocal::io::png::read_gray8(&dir.join(name)).expect("golden image")
}

/// ORB's level-0 candidates: FAST corners (t = 20) 31 px inside the border.
#[allow(dead_code)]
pub fn orb_candidates(img: &sonocal::GrayImage) -> Vec<(u32, u32)> {
    let (w, h) = (img.width as u32, img.height as u32);
    sonocal::detect::fast::detect_in(img, 20, true, (30, 30, img.width - 30, img.height - 30))
        .iter()
        .filter(|c| c.x >= 31 && c.y >= 31 && c.x < w - 31 && c.y < h - 31)
        .map(|c| (c.x, c.y))
        .collect()
}
