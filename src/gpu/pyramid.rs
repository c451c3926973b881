//! The ORB pyramid's resize on the GPU (`shaders/pyramid.wgsl`).
//!
//! Parity contract with `src/detect/pyramid.rs` (`tests/parity_pyramid.rs`): every level
//! bit-exact (the coefficient tables are the CPU's; the shader is integer-only).

use bytemuck::{Pod, Zeroable};
use wgpu::util::DeviceExt;

use crate::detect::pyramid::{coefficients, level_size, N_LEVELS};
use crate::error::{Error, Result};
use crate::gpu::fast::pack_pixels;
use crate::gpu::GpuContext;
use crate::image::GrayImage;

pub const SHADER: &str = include_str!("../../shaders/pyramid.wgsl");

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
        let d = &ctx.device;
        let init = |label: &str, bytes: &[u8], usage| {
            d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytes,
                usage,
            })
        };
        let params = GpuResizeParams {
            src_width: src.width as u32,
            src_height: src.height as u32,
            dst_width: dw as u32,
            dst_height: dh as u32,
        };
        let ub = init(
            "resize params",
            bytemuck::bytes_of(&params),
            wgpu::BufferUsages::UNIFORM,
        );
        let sb = init(
            "resize src",
            bytemuck::cast_slice(&pack_pixels(&src.data)),
            wgpu::BufferUsages::STORAGE,
        );
        let xb = init(
            "resize x",
            bytemuck::cast_slice(&table(&coefficients(src.width, dw))),
            wgpu::BufferUsages::STORAGE,
        );
        let yb = init(
            "resize y",
            bytemuck::cast_slice(&table(&coefficients(src.height, dh))),
            wgpu::BufferUsages::STORAGE,
        );
        let size = (dw * dh * 4) as u64;
        let ob = d.create_buffer(&wgpu::BufferDescriptor {
            label: Some("resize dst"),
            size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let bind = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("resize"),
            layout: &self.resize.get_bind_group_layout(0),
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: ub.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: sb.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: xb.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: yb.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 4,
                    resource: ob.as_entire_binding(),
                },
            ],
        });
        let mut enc = d.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("resize"),
        });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("resize"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.resize);
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups((dw as u32).div_ceil(16), (dh as u32).div_ceil(16), 1);
        }
        ctx.queue.submit([enc.finish()]);
        let raw = ctx.read_back(&ob, size)?;
        let words: &[u32] =
            bytemuck::try_cast_slice(&raw).map_err(|e| Error::Gpu(format!("resize: {e}")))?;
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
