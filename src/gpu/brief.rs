//! Rotated BRIEF on the GPU (`shaders/brief.wgsl`), each sample blurred on demand.
//!
//! Parity contract with `src/detect/orb.rs` (`tests/parity_brief.rs`): for the same
//! keypoints, descriptors bit-exact on the OpenCV golden images. (The blur is f32; a GPU
//! compiler that fuses multiply-adds could flip a rounding that falls within a few ulps of
//! a half, which the test would show.)

use bytemuck::{Pod, Zeroable};

use crate::detect::orb::{angle_cos_sin, blur_taps, level_position, Keypoint, PATTERN};
use crate::error::{Error, Result};
use crate::gpu::{pack_pixels, GpuContext, Step};
use crate::image::GrayImage;

/// The kernel's WGSL with `shaders/orb_level.wgsl` appended (its batched entry points use it).
pub const SHADER: &str = concat!(
    include_str!("../../shaders/brief.wgsl"),
    include_str!("../../shaders/orb_level.wgsl")
);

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

impl GpuBriefPoint {
    /// Where OpenCV samples a keypoint's descriptor: its level position and the cosine
    /// and sine of its angle, computed as the CPU does.
    pub fn of(kp: &Keypoint) -> Self {
        let (x, y) = level_position(kp);
        let (cos_a, sin_a) = angle_cos_sin(kp.angle);
        GpuBriefPoint {
            x: x as u32,
            y: y as u32,
            cos_a,
            sin_a,
        }
    }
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
        let storage = wgpu::BufferUsages::STORAGE;
        let ub = ctx.upload(
            "brief params",
            bytemuck::bytes_of(&params),
            wgpu::BufferUsages::UNIFORM,
        );
        let pb = ctx.upload(
            "brief pixels",
            bytemuck::cast_slice(&pack_pixels(&level.data)),
            storage,
        );
        let kb = ctx.upload("brief points", bytemuck::cast_slice(points), storage);
        let tb = ctx.upload("brief pattern", bytemuck::cast_slice(&pattern), storage);
        let size = points.len() as u64 * 32;
        let ob = ctx.scratch("brief out", size, true);
        let groups = [(points.len() as u32).div_ceil(64), 1, 1];
        ctx.dispatch(
            "brief",
            &[Step {
                pipeline: &self.pipeline,
                bindings: &[(0, &ub), (1, &pb), (2, &kb), (3, &tb), (4, &ob)],
                groups,
            }],
        );
        let raw = ctx.read_back(&ob, size)?;
        Ok(raw
            .chunks_exact(32)
            .map(|c| c.try_into().unwrap_or([0; 32]))
            .collect())
    }
}
