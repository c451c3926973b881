//! FAST on the GPU (`shaders/fast.wgsl`): score pass, then suppression pass, one
//! submission.
//!
//! Parity contract with `src/detect/fast.rs` (`tests/parity_fast.rs`): the corner set
//! and every score bit-exact (integer arithmetic only), compared as sets (the GPU
//! appends corners in no fixed order).

use bytemuck::{Pod, Zeroable};

use crate::detect::fast::Corner;
use crate::error::{Error, Result};
use crate::gpu::{pack_pixels, GpuContext, Step};
use crate::image::GrayImage;

/// The kernel's WGSL with `shaders/orb_level.wgsl` appended (its batched entry points use it).
pub const SHADER: &str = concat!(
    include_str!("../../shaders/fast.wgsl"),
    include_str!("../../shaders/orb_level.wgsl")
);
/// Workgroup edge of both entry points (shaders/fast.wgsl `@workgroup_size(16, 16)`).
pub const FAST_WORKGROUP: u32 = 16;

/// WGSL twin: `FastParams`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuFastParams {
    pub width: u32,
    pub height: u32,
    pub threshold: u32,
    pub capacity: u32,
    pub x0: u32,
    pub y0: u32,
    pub x1: u32,
    pub y1: u32,
}

#[derive(Debug)]
pub struct FastKernel {
    score: wgpu::ComputePipeline,
    nms: wgpu::ComputePipeline,
}

impl FastKernel {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let m = ctx.shader("fast.wgsl", SHADER)?;
        Ok(FastKernel {
            score: ctx.pipeline(&m, "fast.wgsl", "fast_score")?,
            nms: ctx.pipeline(&m, "fast.wgsl", "fast_nms")?,
        })
    }

    /// [`crate::detect::fast::detect_in`] with suppression, on the GPU.
    pub fn detect_in(
        &self,
        ctx: &GpuContext,
        img: &GrayImage,
        threshold: i32,
        rect: (usize, usize, usize, usize),
    ) -> Result<Vec<Corner>> {
        let (w, h) = (img.width, img.height);
        if w < 7 || h < 7 {
            return Ok(Vec::new());
        }
        let (x0, y0) = (rect.0.max(3), rect.1.max(3));
        let (x1, y1) = (rect.2.min(w - 3), rect.3.min(h - 3));
        if x0 >= x1 || y0 >= y1 {
            return Ok(Vec::new());
        }
        let bytes = (w * h) as u64;
        let max_binding = ctx.limits.max_storage_buffer_binding_size;
        if bytes * 4 > max_binding {
            return Err(Error::Gpu(format!("a {w}×{h} frame needs {} B of scores, above the adapter's {max_binding} B storage binding limit", bytes * 4)));
        }
        // Strict 3×3 maxima are never 8-adjacent: at most one in each 2×2 block of the
        // rectangle (a quarter of a large one, half of a one-row one).
        let capacity = ((x1 - x0).div_ceil(2) * (y1 - y0).div_ceil(2)) as u32;
        let params = GpuFastParams {
            width: w as u32,
            height: h as u32,
            threshold: threshold.clamp(0, 255) as u32,
            capacity,
            x0: x0 as u32,
            y0: y0 as u32,
            x1: x1 as u32,
            y1: y1 as u32,
        };
        let ub = ctx.upload(
            "fast params",
            bytemuck::bytes_of(&params),
            wgpu::BufferUsages::UNIFORM,
        );
        let pb = ctx.upload(
            "fast pixels",
            bytemuck::cast_slice(&pack_pixels(&img.data)),
            wgpu::BufferUsages::STORAGE,
        );
        let sb = ctx.scratch("fast scores", bytes * 4, false);
        let words_out = 1 + 3 * capacity as usize;
        let cb = ctx.scratch("fast corners", words_out as u64 * 4, true);
        let groups = [
            ((x1 - x0) as u32).div_ceil(FAST_WORKGROUP),
            ((y1 - y0) as u32).div_ceil(FAST_WORKGROUP),
            1,
        ];
        ctx.dispatch(
            "fast",
            &[
                Step {
                    pipeline: &self.score,
                    bindings: &[(0, &ub), (1, &pb), (2, &sb)],
                    groups,
                },
                Step {
                    pipeline: &self.nms,
                    bindings: &[(0, &ub), (2, &sb), (3, &cb)],
                    groups,
                },
            ],
        );
        let words: Vec<u32> = ctx.read("fast corners", &cb, words_out)?;
        let n = words[0] as usize;
        if n > capacity as usize {
            return Err(Error::Gpu(format!(
                "FAST found {n} corners, more than the {capacity} a {}×{} rectangle can hold",
                x1 - x0,
                y1 - y0
            )));
        }
        Ok((0..n)
            .map(|k| Corner {
                x: words[1 + 3 * k],
                y: words[2 + 3 * k],
                score: words[3 + 3 * k].min(255) as u8,
            })
            .collect())
    }
}
