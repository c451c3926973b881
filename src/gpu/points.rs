//! The host side shared by the per-keypoint kernels (`harris.wgsl`, `orient.wgsl`): one
//! invocation per point of one level image, one f32 out per point.

use bytemuck::{Pod, Zeroable};

use crate::error::{Error, Result};
use crate::gpu::{pack_pixels, GpuContext, Step};
use crate::image::GrayImage;

/// WGSL twin: `HarrisParams` (harris.wgsl) and `OrientParams` (orient.wgsl).
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuPointParams {
    pub width: u32,
    pub height: u32,
    pub count: u32,
    pub pad: u32,
}

/// Workgroup size of both entry points (`@workgroup_size(64)`).
pub const POINTS_WORKGROUP: u32 = 64;

/// A compiled per-point kernel and how close to the edge its points may lie.
#[derive(Debug)]
pub struct PointKernel {
    pipeline: wgpu::ComputePipeline,
    name: &'static str,
    /// Points must be at least this far from every edge (the kernel's reach + 1).
    margin: u32,
}

impl PointKernel {
    pub fn new(
        ctx: &GpuContext,
        file: &'static str,
        source: &str,
        entry: &'static str,
        margin: u32,
    ) -> Result<Self> {
        let m = ctx.shader(file, source)?;
        Ok(PointKernel {
            pipeline: ctx.pipeline(&m, file, entry)?,
            name: entry,
            margin,
        })
    }

    /// Bindings: 0 params, 1 pixels, 2 points (`x | y << 16`), 3 the f32 results.
    pub fn run(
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
                "{}×{} is above {}'s 65535-pixel coordinates",
                img.width, img.height, self.name
            )));
        }
        let m = self.margin;
        if let Some(p) = points.iter().find(|&&(x, y)| {
            x < m || y < m || (x + m) as usize >= img.width || (y + m) as usize >= img.height
        }) {
            return Err(Error::Invalid(format!(
                "{} point {p:?} is within {m} px of the {}×{} image's edge",
                self.name, img.width, img.height
            )));
        }
        let params = GpuPointParams {
            width: img.width as u32,
            height: img.height as u32,
            count: points.len() as u32,
            pad: 0,
        };
        let packed: Vec<u32> = points.iter().map(|&(x, y)| x | y << 16).collect();
        let ub = ctx.upload(
            "point params",
            bytemuck::bytes_of(&params),
            wgpu::BufferUsages::UNIFORM,
        );
        let pb = ctx.upload(
            "point pixels",
            bytemuck::cast_slice(&pack_pixels(&img.data)),
            wgpu::BufferUsages::STORAGE,
        );
        let kb = ctx.upload(
            "points",
            bytemuck::cast_slice(&packed),
            wgpu::BufferUsages::STORAGE,
        );
        let ob = ctx.scratch("point results", points.len() as u64 * 4, true);
        let groups = [(points.len() as u32).div_ceil(POINTS_WORKGROUP), 1, 1];
        ctx.dispatch(
            self.name,
            &[Step {
                pipeline: &self.pipeline,
                bindings: &[(0, &ub), (1, &pb), (2, &kb), (3, &ob)],
                groups,
            }],
        );
        ctx.read(self.name, &ob, points.len())
    }
}
