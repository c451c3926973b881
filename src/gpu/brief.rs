//! Rotated BRIEF on the GPU (`shaders/brief.wgsl`), each sample blurred on demand.
//!
//! Parity contract with `src/detect/orb.rs` (`tests/parity_brief.rs`): for the same
//! keypoints, descriptors bit-exact on the OpenCV golden images. (The blur is f32; a GPU
//! compiler that fuses multiply-adds could flip a rounding that falls within a few ulps of
//! a half, which the test would show.)

use bytemuck::{Pod, Zeroable};
use wgpu::util::DeviceExt;

use crate::detect::orb::{blur_taps, PATTERN};
use crate::error::{Error, Result};
use crate::gpu::fast::pack_pixels;
use crate::gpu::GpuContext;
use crate::image::GrayImage;

pub const SHADER: &str = include_str!("../../shaders/brief.wgsl");

/// WGSL twin: `BriefParams`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuBriefParams {
    pub width: u32,
    pub height: u32,
    pub count: u32,
    pub pad: u32,
    pub taps: [f32; 8],
}

/// WGSL twin: `BriefPoint`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuBriefPoint {
    pub x: u32,
    pub y: u32,
    pub cos_a: f32,
    pub sin_a: f32,
}

#[derive(Debug)]
pub struct BriefKernel {
    pipeline: wgpu::ComputePipeline,
}

/// Samples reach 13·√2 ≈ 18.4 px from the keypoint, and the blur 3 more.
pub const BRIEF_MARGIN: u32 = 22;

impl BriefKernel {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let m = ctx.shader("brief.wgsl", SHADER)?;
        Ok(BriefKernel {
            pipeline: ctx.pipeline(&m, "brief.wgsl", "brief")?,
        })
    }

    /// Descriptors of keypoints on one level image, each at least [`BRIEF_MARGIN`] px from
    /// every edge.
    pub fn describe(
        &self,
        ctx: &GpuContext,
        level: &GrayImage,
        points: &[GpuBriefPoint],
    ) -> Result<Vec<[u8; 32]>> {
        if points.is_empty() {
            return Ok(Vec::new());
        }
        let m = BRIEF_MARGIN;
        if let Some(p) = points.iter().find(|p| {
            p.x < m || p.y < m || p.x + m >= level.width as u32 || p.y + m >= level.height as u32
        }) {
            return Err(Error::Invalid(format!(
                "BRIEF point ({}, {}) is within {m} px of the {}×{} level's edge",
                p.x, p.y, level.width, level.height
            )));
        }
        let t = blur_taps();
        let params = GpuBriefParams {
            width: level.width as u32,
            height: level.height as u32,
            count: points.len() as u32,
            pad: 0,
            taps: [t[0], t[1], t[2], t[3], t[4], t[5], t[6], 0.0],
        };
        let pattern: Vec<[i32; 4]> = PATTERN.iter().map(|p| p.map(|v| v as i32)).collect();
        let d = &ctx.device;
        let init = |label: &str, bytes: &[u8], usage| {
            d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytes,
                usage,
            })
        };
        let ub = init(
            "brief params",
            bytemuck::bytes_of(&params),
            wgpu::BufferUsages::UNIFORM,
        );
        let pb = init(
            "brief pixels",
            bytemuck::cast_slice(&pack_pixels(&level.data)),
            wgpu::BufferUsages::STORAGE,
        );
        let kb = init(
            "brief points",
            bytemuck::cast_slice(points),
            wgpu::BufferUsages::STORAGE,
        );
        let tb = init(
            "brief pattern",
            bytemuck::cast_slice(&pattern),
            wgpu::BufferUsages::STORAGE,
        );
        let size = points.len() as u64 * 32;
        let ob = d.create_buffer(&wgpu::BufferDescriptor {
            label: Some("brief out"),
            size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let bind = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("brief"),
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
                    resource: tb.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 4,
                    resource: ob.as_entire_binding(),
                },
            ],
        });
        let mut enc = d.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("brief"),
        });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("brief"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups((points.len() as u32).div_ceil(64), 1, 1);
        }
        ctx.queue.submit([enc.finish()]);
        let raw = ctx.read_back(&ob, size)?;
        Ok(raw
            .chunks_exact(32)
            .map(|c| c.try_into().unwrap_or([0; 32]))
            .collect())
    }
}
