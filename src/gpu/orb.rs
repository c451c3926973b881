//! ORB with every kernel on the GPU: pyramid, FAST, Harris, orientation, BRIEF; the two
//! `retainBest` cuts (a partial sort) stay on the CPU between them.
//!
//! Parity contract (`tests/parity_orb.rs`): the keypoint set and descriptors equal the CPU
//! path's — and so OpenCV's — on the golden images. Each stage is a round trip for now;
//! chaining them into one submission per cycle is issue #3's next step.

use crate::detect::orb::{
    candidates, fast_rect, level_keypoint, level_quotas, level_used, retain_best, Keypoint,
    OrbResult,
};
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
            if !level_used(quota, w, h) {
                continue;
            }
            let corners = self.fast.detect_in(
                ctx,
                level,
                crate::detect::fast::FAST_THRESHOLD,
                fast_rect(w, h),
            )?;
            let mut pts = candidates(corners, w, h);
            // The GPU appends corners in no fixed order; sort into the CPU's scan order so that
            // the output order is deterministic (retainBest itself does not depend on it).
            pts.sort_by_key(|p| (p.y, p.x));
            retain_best(&mut pts, 2 * quota);
            let xy: Vec<(u32, u32)> = pts.iter().map(|p| (p.x, p.y)).collect();
            for (p, r) in pts.iter_mut().zip(self.harris.responses(ctx, level, &xy)?) {
                p.response = r;
            }
            retain_best(&mut pts, quota);
            let xy: Vec<(u32, u32)> = pts.iter().map(|p| (p.x, p.y)).collect();
            let angles = self.orient.angles(ctx, level, &xy)?;
            let kps: Vec<Keypoint> = pts
                .iter()
                .zip(&angles)
                .map(|(p, &angle)| level_keypoint(p, angle, l))
                .collect();
            let bp: Vec<GpuBriefPoint> = kps.iter().map(GpuBriefPoint::of).collect();
            out.descriptors
                .extend(self.brief.describe(ctx, level, &bp)?);
            out.keypoints.extend(kps);
        }
        Ok(out)
    }
}
