//! ORB with every kernel on the GPU: pyramid, FAST, Harris, orientation, BRIEF; the two
//! `retainBest` cuts (a partial sort) stay on the CPU between them.
//!
//! Parity contract (`tests/parity_orb.rs`): the keypoint set and descriptors equal the CPU
//! path's — and so OpenCV's — on the golden images. Each stage is a round trip for now;
//! chaining them into one submission per cycle is issue #3's next step.

use crate::detect::orb::{
    level_position, level_quotas, retain_best, Keypoint, LevelPoint, OrbResult, EDGE_THRESHOLD,
    PATCH_SIZE,
};
use crate::detect::pyramid;
use crate::error::Result;
use crate::gpu::brief::{BriefKernel, GpuBriefPoint};
use crate::gpu::fast::FastKernel;
use crate::gpu::harris::HarrisKernel;
use crate::gpu::orient::OrientKernel;
use crate::gpu::pyramid::PyramidKernel;
use crate::gpu::GpuContext;
use crate::image::GrayImage;

/// The five ORB pipelines.
#[derive(Debug)]
pub struct OrbKernels {
    pub pyramid: PyramidKernel,
    pub fast: FastKernel,
    pub harris: HarrisKernel,
    pub orient: OrientKernel,
    pub brief: BriefKernel,
}

impl OrbKernels {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(OrbKernels {
            pyramid: PyramidKernel::new(ctx)?,
            fast: FastKernel::new(ctx)?,
            harris: HarrisKernel::new(ctx)?,
            orient: OrientKernel::new(ctx)?,
            brief: BriefKernel::new(ctx)?,
        })
    }

    /// [`crate::detect::orb::detect_and_compute`] on the GPU.
    pub fn detect_and_compute(
        &self,
        ctx: &GpuContext,
        img: &GrayImage,
        nfeatures: usize,
    ) -> Result<OrbResult> {
        let levels = self.pyramid.build(ctx, img)?;
        let quotas = level_quotas(nfeatures);
        let mut out = OrbResult {
            keypoints: Vec::new(),
            descriptors: Vec::new(),
        };
        for (l, level) in levels.iter().enumerate() {
            let quota = quotas[l];
            let (w, h) = (level.width, level.height);
            if quota == 0 || w <= 2 * EDGE_THRESHOLD || h <= 2 * EDGE_THRESHOLD {
                continue;
            }
            let e = EDGE_THRESHOLD - 1;
            let mut pts: Vec<LevelPoint> = self
                .fast
                .detect_in(
                    ctx,
                    level,
                    crate::detect::fast::FAST_THRESHOLD,
                    (e, e, w - e, h - e),
                )?
                .into_iter()
                .filter(|c| {
                    let (x, y) = (c.x as usize, c.y as usize);
                    x >= EDGE_THRESHOLD
                        && x < w - EDGE_THRESHOLD
                        && y >= EDGE_THRESHOLD
                        && y < h - EDGE_THRESHOLD
                })
                .map(|c| LevelPoint {
                    x: c.x,
                    y: c.y,
                    response: c.score as f32,
                })
                .collect();
            // The GPU appends corners in no fixed order; sort so that ties resolve as the CPU's scan.
            pts.sort_by_key(|p| (p.y, p.x));
            retain_best(&mut pts, 2 * quota);
            let xy: Vec<(u32, u32)> = pts.iter().map(|p| (p.x, p.y)).collect();
            for (p, r) in pts.iter_mut().zip(self.harris.responses(ctx, level, &xy)?) {
                p.response = r;
            }
            retain_best(&mut pts, quota);
            let xy: Vec<(u32, u32)> = pts.iter().map(|p| (p.x, p.y)).collect();
            let angles = self.orient.angles(ctx, level, &xy)?;
            let s = pyramid::level_scale(l);
            let kps: Vec<Keypoint> = pts
                .iter()
                .zip(&angles)
                .map(|(p, &angle)| Keypoint {
                    x: p.x as f32 * s,
                    y: p.y as f32 * s,
                    size: PATCH_SIZE as f32 * s,
                    angle,
                    response: p.response,
                    octave: l as u32,
                })
                .collect();
            let bp: Vec<GpuBriefPoint> = kps
                .iter()
                .map(|kp| {
                    let (x, y) = level_position(kp);
                    let (c, sn) = crate::detect::orb::angle_cos_sin(kp.angle);
                    GpuBriefPoint {
                        x: x as u32,
                        y: y as u32,
                        cos_a: c,
                        sin_a: sn,
                    }
                })
                .collect();
            out.descriptors
                .extend(self.brief.describe(ctx, level, &bp)?);
            out.keypoints.extend(kps);
        }
        Ok(out)
    }
}
