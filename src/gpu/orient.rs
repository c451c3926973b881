//! Keypoint orientation on the GPU (`shaders/orient.wgsl`).
//!
//! Parity contract with `src/detect/orb.rs` `ic_angle` (`tests/parity_orient.rs`): the
//! integer moments are exact; fastAtan2 in f32 may differ by fused multiply-adds, so angles
//! agree within 1e-3 degrees (the polynomial's own error is ~0.01°).

use crate::error::Result;
use crate::gpu::points::PointKernel;
use crate::gpu::GpuContext;
use crate::image::GrayImage;

/// The kernel's WGSL with `shaders/orb_level.wgsl` appended (its batched entry points use it).
pub const SHADER: &str = concat!(
    include_str!("../../shaders/orient.wgsl"),
    include_str!("../../shaders/orb_level.wgsl")
);

#[derive(Debug)]
pub struct OrientKernel(PointKernel);

impl OrientKernel {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        // The radius-15 patch.
        Ok(OrientKernel(PointKernel::new(
            ctx,
            "orient.wgsl",
            SHADER,
            "orient",
            16,
        )?))
    }

    /// Angles (degrees) at integer points, each at least 16 px from every edge of `img`.
    pub fn angles(
        &self,
        ctx: &GpuContext,
        img: &GrayImage,
        points: &[(u32, u32)],
    ) -> Result<Vec<f32>> {
        self.0.run(ctx, img, points)
    }
}
