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
