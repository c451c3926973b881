//! Harris responses on the GPU (`shaders/harris.wgsl`).
//!
//! Parity contract with `src/detect/orb.rs` `harris_response` (`tests/parity_harris.rs`):
//! the integer sums are exact; the f32 formula may differ where the GPU compiler fuses a
//! multiply and an add, so responses agree within a relative 1e-5 (a few float steps).

use crate::error::Result;
use crate::gpu::points::PointKernel;
use crate::gpu::GpuContext;
use crate::image::GrayImage;

/// The kernel's WGSL with `shaders/orb_level.wgsl` appended (its batched entry points use it).
pub const SHADER: &str = concat!(
    include_str!("../../shaders/harris.wgsl"),
    include_str!("../../shaders/orb_level.wgsl")
);

#[derive(Debug)]
pub struct HarrisKernel(PointKernel);

impl HarrisKernel {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        // The 7×7 block and its gradients reach 4 px.
        Ok(HarrisKernel(PointKernel::new(
            ctx,
            "harris.wgsl",
            SHADER,
            "harris",
            4,
        )?))
    }

    /// Responses at integer points, each at least 4 px from every edge of `img`.
    pub fn responses(
        &self,
        ctx: &GpuContext,
        img: &GrayImage,
        points: &[(u32, u32)],
    ) -> Result<Vec<f32>> {
        self.0.run(ctx, img, points)
    }
}
