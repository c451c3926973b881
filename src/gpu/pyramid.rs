//! The ORB pyramid's resize on the GPU (`shaders/pyramid.wgsl`).
//!
//! Parity contract with `src/detect/pyramid.rs` (`tests/parity_pyramid.rs`): every level
//! bit-exact (the coefficient tables are the CPU's; the shader is integer-only).

use bytemuck::{Pod, Zeroable};

use crate::detect::pyramid::{coefficients, level_size, N_LEVELS};
use crate::error::{Error, Result};
use crate::gpu::{pack_pixels, GpuContext, Step};
use crate::image::GrayImage;

/// The kernel's WGSL with `shaders/orb_level.wgsl` appended (its batched entry points use it).
pub const SHADER: &str = concat!(
    include_str!("../../shaders/pyramid.wgsl"),
    include_str!("../../shaders/orb_level.wgsl")
);

/// WGSL twin: `ResizeParams`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuResizeParams {
    pub src_width: u32,
    pub src_height: u32,
    pub dst_width: u32,
    pub dst_height: u32,
}

#[derive(Debug)]
pub struct PyramidKernel {
    resize: wgpu::ComputePipeline,
}

fn table(c: &[(usize, u32, u32)]) -> Vec<u32> {
    c.iter()
        .flat_map(|&(i, w0, w1)| [i as u32, w0, w1])
        .collect()
}

impl PyramidKernel {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let m = ctx.shader("pyramid.wgsl", SHADER)?;
        Ok(PyramidKernel {
            resize: ctx.pipeline(&m, "pyramid.wgsl", "resize")?,
        })
    }

    /// One resize, as [`crate::detect::pyramid::resize_linear_exact`].
    pub fn resize(
        &self,
        ctx: &GpuContext,
        src: &GrayImage,
        dw: usize,
        dh: usize,
    ) -> Result<GrayImage> {
        if src.width == 0 || src.height == 0 || dw == 0 || dh == 0 {
            return Err(Error::Gpu(format!(
                "cannot resize {}×{} to {dw}×{dh}",
                src.width, src.height
            )));
        }
        let params = GpuResizeParams {
            src_width: src.width as u32,
            src_height: src.height as u32,
            dst_width: dw as u32,
            dst_height: dh as u32,
        };
        let storage = wgpu::BufferUsages::STORAGE;
        let ub = ctx.upload(
            "resize params",
            bytemuck::bytes_of(&params),
            wgpu::BufferUsages::UNIFORM,
        );
        let sb = ctx.upload(
            "resize src",
            bytemuck::cast_slice(&pack_pixels(&src.data)),
            storage,
        );
        let xb = ctx.upload(
            "resize x",
            bytemuck::cast_slice(&table(&coefficients(src.width, dw))),
            storage,
        );
        let yb = ctx.upload(
            "resize y",
            bytemuck::cast_slice(&table(&coefficients(src.height, dh))),
            storage,
        );
        let ob = ctx.scratch("resize dst", (dw * dh * 4) as u64, true);
        let groups = [(dw as u32).div_ceil(16), (dh as u32).div_ceil(16), 1];
        ctx.dispatch(
            "resize",
            &[Step {
                pipeline: &self.resize,
                bindings: &[(0, &ub), (1, &sb), (2, &xb), (3, &yb), (4, &ob)],
                groups,
            }],
        );
        let words: Vec<u32> = ctx.read("resize", &ob, dw * dh)?;
        GrayImage::from_vec(dw, dh, words.iter().map(|&v| v.min(255) as u8).collect())
            .ok_or_else(|| Error::Gpu("resize: wrong output size".into()))
    }

    /// The eight unpadded levels, as [`crate::detect::pyramid::build`].
    pub fn build(&self, ctx: &GpuContext, img: &GrayImage) -> Result<Vec<GrayImage>> {
        let mut levels = vec![img.clone()];
        for l in 1..N_LEVELS {
            let (w, h) = level_size(img.width, img.height, l);
            let next = self.resize(ctx, &levels[l - 1], w.max(1), h.max(1))?;
            levels.push(next);
        }
        Ok(levels)
    }
}
