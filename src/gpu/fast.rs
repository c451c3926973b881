//! FAST on the GPU (`shaders/fast.wgsl`): score pass, then suppression pass, one
//! submission.
//!
//! Parity contract with `src/detect/fast.rs` (`tests/parity_fast.rs`): the corner set
//! and every score bit-exact (integer arithmetic only), compared as sets (the GPU
//! appends corners in no fixed order).

use bytemuck::{Pod, Zeroable};
use wgpu::util::DeviceExt;

use crate::detect::fast::Corner;
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::image::GrayImage;

pub const SHADER: &str = include_str!("../../shaders/fast.wgsl");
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

/// Packs 8-bit pixels four to a u32 (little-endian), padding the tail with zeros.
pub fn pack_pixels(data: &[u8]) -> Vec<u32> {
    data.chunks(4)
        .map(|c| {
            c.iter()
                .enumerate()
                .fold(0u32, |w, (i, &b)| w | (b as u32) << (8 * i))
        })
        .collect()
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
        // Every pixel of the rectangle could be a corner, though NMS keeps at most a quarter.
        let capacity = (((x1 - x0) * (y1 - y0)).div_ceil(4) + 1) as u32;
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
        let d = &ctx.device;
        let ub = d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("fast params"),
            contents: bytemuck::bytes_of(&params),
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let pb = d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("fast pixels"),
            contents: bytemuck::cast_slice(&pack_pixels(&img.data)),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let sb = d.create_buffer(&wgpu::BufferDescriptor {
            label: Some("fast scores"),
            size: bytes * 4,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        let out_size = (1 + 3 * capacity as u64) * 4;
        let cb = d.create_buffer(&wgpu::BufferDescriptor {
            label: Some("fast corners"),
            size: out_size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let entries = [
            wgpu::BindGroupEntry {
                binding: 0,
                resource: ub.as_entire_binding(),
            },
            wgpu::BindGroupEntry {
                binding: 1,
                resource: pb.as_entire_binding(),
            },
            wgpu::BindGroupEntry {
                binding: 2,
                resource: sb.as_entire_binding(),
            },
            wgpu::BindGroupEntry {
                binding: 3,
                resource: cb.as_entire_binding(),
            },
        ];
        let bind_score = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("fast score"),
            layout: &self.score.get_bind_group_layout(0),
            entries: &entries[..3],
        });
        let nms_entries = [entries[0].clone(), entries[2].clone(), entries[3].clone()];
        let bind_nms = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("fast nms"),
            layout: &self.nms.get_bind_group_layout(0),
            entries: &nms_entries,
        });
        let gx = ((x1 - x0) as u32).div_ceil(FAST_WORKGROUP);
        let gy = ((y1 - y0) as u32).div_ceil(FAST_WORKGROUP);
        let mut enc = d.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("fast"),
        });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("fast"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.score);
            pass.set_bind_group(0, &bind_score, &[]);
            pass.dispatch_workgroups(gx, gy, 1);
            pass.set_pipeline(&self.nms);
            pass.set_bind_group(0, &bind_nms, &[]);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        ctx.queue.submit([enc.finish()]);
        let raw = ctx.read_back(&cb, out_size)?;
        let words: &[u32] =
            bytemuck::try_cast_slice(&raw).map_err(|e| Error::Gpu(format!("fast corners: {e}")))?;
        let n = (words[0] as usize).min(capacity as usize);
        Ok((0..n)
            .map(|k| Corner {
                x: words[1 + 3 * k],
                y: words[2 + 3 * k],
                score: words[3 + 3 * k].min(255) as u8,
            })
            .collect())
    }
}
