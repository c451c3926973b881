//! Keypoint orientation on the GPU (`shaders/orient.wgsl`).
//!
//! Parity contract with `src/detect/orb.rs` `ic_angle` (`tests/parity_orient.rs`): the
//! integer moments are exact; fastAtan2 in f32 may differ by fused multiply-adds, so angles
//! agree within 1e-3 degrees (the polynomial's own error is ~0.01°).

use bytemuck::{Pod, Zeroable};
use wgpu::util::DeviceExt;

use crate::error::{Error, Result};
use crate::gpu::fast::pack_pixels;
use crate::gpu::GpuContext;
use crate::image::GrayImage;

pub const SHADER: &str = include_str!("../../shaders/orient.wgsl");

/// WGSL twin: `OrientParams`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuOrientParams {
    pub width: u32,
    pub height: u32,
    pub count: u32,
    pub pad: u32,
}

#[derive(Debug)]
pub struct OrientKernel {
    pipeline: wgpu::ComputePipeline,
}

impl OrientKernel {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let m = ctx.shader("orient.wgsl", SHADER)?;
        Ok(OrientKernel {
            pipeline: ctx.pipeline(&m, "orient.wgsl", "orient")?,
        })
    }

    /// Angles (degrees) at integer points, each at least 16 px from every edge of `img`.
    pub fn angles(
        &self,
        ctx: &GpuContext,
        img: &GrayImage,
        points: &[(u32, u32)],
    ) -> Result<Vec<f32>> {
        if points.is_empty() {
            return Ok(Vec::new());
        }
        if img.width > 65535 || img.height > 65535 {
            return Err(Error::Gpu(format!(
                "{}×{} is above orient.wgsl's 65535-pixel coordinates",
                img.width, img.height
            )));
        }
        if let Some(p) = points.iter().find(|&&(x, y)| {
            x < 16 || y < 16 || x as usize + 16 >= img.width || y as usize + 16 >= img.height
        }) {
            return Err(Error::Invalid(format!(
                "orientation point {p:?} is within 16 px of the {}×{} image's edge",
                img.width, img.height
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
        let params = GpuOrientParams {
            width: img.width as u32,
            height: img.height as u32,
            count: points.len() as u32,
            pad: 0,
        };
        let packed: Vec<u32> = points.iter().map(|&(x, y)| x | y << 16).collect();
        let ub = init(
            "orient params",
            bytemuck::bytes_of(&params),
            wgpu::BufferUsages::UNIFORM,
        );
        let pb = init(
            "orient pixels",
            bytemuck::cast_slice(&pack_pixels(&img.data)),
            wgpu::BufferUsages::STORAGE,
        );
        let kb = init(
            "orient points",
            bytemuck::cast_slice(&packed),
            wgpu::BufferUsages::STORAGE,
        );
        let size = points.len() as u64 * 4;
        let ob = d.create_buffer(&wgpu::BufferDescriptor {
            label: Some("orient out"),
            size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let bind = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("orient"),
            layout: &self.pipeline.get_bind_group_layout(0),
            entries: &[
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
                    resource: kb.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: ob.as_entire_binding(),
                },
            ],
        });
        let mut enc = d.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("orient"),
        });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("orient"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups((points.len() as u32).div_ceil(64), 1, 1);
        }
        ctx.queue.submit([enc.finish()]);
        let raw = ctx.read_back(&ob, size)?;
        Ok(bytemuck::try_cast_slice::<u8, f32>(&raw)
            .map_err(|e| Error::Gpu(format!("orient: {e}")))?
            .to_vec())
    }
}
