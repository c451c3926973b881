//! Harris responses on the GPU (`shaders/harris.wgsl`).
//!
//! Parity contract with `src/detect/orb.rs` `harris_response` (`tests/parity_harris.rs`):
//! the integer sums are exact; the f32 formula may differ where the GPU compiler fuses a
//! multiply and an add, so responses agree within a relative 1e-5 (a few float steps).

use bytemuck::{Pod, Zeroable};
use wgpu::util::DeviceExt;

use crate::error::{Error, Result};
use crate::gpu::fast::pack_pixels;
use crate::gpu::GpuContext;
use crate::image::GrayImage;

pub const SHADER: &str = include_str!("../../shaders/harris.wgsl");

/// WGSL twin: `HarrisParams`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuHarrisParams {
    pub width: u32,
    pub height: u32,
    pub count: u32,
    pub pad: u32,
}

#[derive(Debug)]
pub struct HarrisKernel {
    pipeline: wgpu::ComputePipeline,
}

impl HarrisKernel {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let m = ctx.shader("harris.wgsl", SHADER)?;
        Ok(HarrisKernel {
            pipeline: ctx.pipeline(&m, "harris.wgsl", "harris")?,
        })
    }

    /// Responses at integer points, each at least 4 px from every edge of `img`.
    pub fn responses(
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
                "{}×{} is above harris.wgsl's 65535-pixel coordinates",
                img.width, img.height
            )));
        }
        if let Some(p) = points.iter().find(|&&(x, y)| {
            x < 4 || y < 4 || x as usize + 4 >= img.width || y as usize + 4 >= img.height
        }) {
            return Err(Error::Invalid(format!(
                "Harris point {p:?} is within 4 px of the {}×{} image's edge",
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
        let params = GpuHarrisParams {
            width: img.width as u32,
            height: img.height as u32,
            count: points.len() as u32,
            pad: 0,
        };
        let packed: Vec<u32> = points.iter().map(|&(x, y)| x | y << 16).collect();
        let ub = init(
            "harris params",
            bytemuck::bytes_of(&params),
            wgpu::BufferUsages::UNIFORM,
        );
        let pb = init(
            "harris pixels",
            bytemuck::cast_slice(&pack_pixels(&img.data)),
            wgpu::BufferUsages::STORAGE,
        );
        let kb = init(
            "harris points",
            bytemuck::cast_slice(&packed),
            wgpu::BufferUsages::STORAGE,
        );
        let size = points.len() as u64 * 4;
        let ob = d.create_buffer(&wgpu::BufferDescriptor {
            label: Some("harris out"),
            size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let bind = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("harris"),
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
            label: Some("harris"),
        });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("harris"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups((points.len() as u32).div_ceil(64), 1, 1);
        }
        ctx.queue.submit([enc.finish()]);
        let raw = ctx.read_back(&ob, size)?;
        Ok(bytemuck::try_cast_slice::<u8, f32>(&raw)
            .map_err(|e| Error::Gpu(format!("harris: {e}")))?
            .to_vec())
    }
}
