//! ORB for a batch of frames on the GPU: every frame's pixels uploaded once, the whole
//! pyramid, FAST, both `retainBest` cuts, Harris and the orientation for every frame and
//! level in one submission; the descriptors in a second. Between the two only the kept
//! keypoints come back: BRIEF samples at `round(x·cos θ − y·sin θ)` with cos and sin
//! computed in f64 as OpenCV does (`detect::orb::angle_cos_sin`), which no GPU
//! reproduces bit for bit, so the host computes them for the kept keypoints (a few
//! hundred numbers per frame) and the levels stay on the GPU for the second submission.
//!
//! The batch's buffers and records are laid out in `layout.rs`. Uses the CPU ORB
//! ([`crate::detect::orb`]) as its contract and the kernels beside it.
//!
//! Parity contract with `src/detect/orb.rs` (`tests/parity_orb.rs`): the pyramid, FAST,
//! the score cut and the descriptors are exact; Harris is within the tolerance of
//! `src/gpu/harris.rs`, so the Harris cut can differ from the CPU's only where two
//! responses within that tolerance straddle the cut. On the OpenCV goldens the keypoints
//! and descriptors equal the CPU's (= OpenCV's). A frame whose kept keypoints overflow
//! their slots (more than `2·quota + 16` ties at the Harris cut) is computed on the CPU;
//! [`OrbBatch::on_cpu`] lists those frames.

use std::sync::Mutex;

mod layout;

pub use layout::{GpuImage, GpuOrbLevel};
use layout::{Layout, Pool, PoolKey, POINT_GROUPS, STAGE_KEPT};

use crate::detect::orb::{
    candidates_order, detect_and_compute, level_keypoint, LevelPoint, OrbResult,
};
use crate::detect::pyramid::N_LEVELS;
use crate::error::{Error, Result};
use crate::gpu::brief::{GpuBriefParams, GpuBriefPoint};
use crate::gpu::{GpuContext, Step};
use crate::image::GrayImage;

/// `shaders/retain.wgsl` with the shared `orb_level.wgsl`.
pub const RETAIN_SHADER: &str = concat!(
    include_str!("../../../shaders/retain.wgsl"),
    include_str!("../../../shaders/orb_level.wgsl")
);

/// One batch's results.
#[derive(Debug, Clone, Default)]
pub struct OrbBatch {
    /// Per frame, as [`detect_and_compute`].
    pub results: Vec<OrbResult>,
    /// Frames whose kept keypoints overflowed their slots and ran on the CPU.
    pub on_cpu: Vec<usize>,
}

/// The batched ORB pipelines.
#[derive(Debug)]
pub struct OrbKernel {
    resize: wgpu::ComputePipeline,
    fast_score: wgpu::ComputePipeline,
    fast_nms: wgpu::ComputePipeline,
    retain_fast: wgpu::ComputePipeline,
    harris: wgpu::ComputePipeline,
    retain_harris: wgpu::ComputePipeline,
    orient: wgpu::ComputePipeline,
    brief: wgpu::ComputePipeline,
    pool: Mutex<Option<Pool>>,
}

impl OrbKernel {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let pyr = ctx.shader("pyramid.wgsl", crate::gpu::pyramid::SHADER)?;
        let fast = ctx.shader("fast.wgsl", crate::gpu::fast::SHADER)?;
        let retain = ctx.shader("retain.wgsl", RETAIN_SHADER)?;
        let harris = ctx.shader("harris.wgsl", crate::gpu::harris::SHADER)?;
        let orient = ctx.shader("orient.wgsl", crate::gpu::orient::SHADER)?;
        let brief = ctx.shader("brief.wgsl", crate::gpu::brief::SHADER)?;
        Ok(OrbKernel {
            resize: ctx.pipeline(&pyr, "pyramid.wgsl", "resize_batch")?,
            fast_score: ctx.pipeline(&fast, "fast.wgsl", "fast_score_batch")?,
            fast_nms: ctx.pipeline(&fast, "fast.wgsl", "fast_nms_batch")?,
            retain_fast: ctx.pipeline(&retain, "retain.wgsl", "retain_fast")?,
            harris: ctx.pipeline(&harris, "harris.wgsl", "harris_batch")?,
            retain_harris: ctx.pipeline(&retain, "retain.wgsl", "retain_harris")?,
            orient: ctx.pipeline(&orient, "orient.wgsl", "orient_batch")?,
            brief: ctx.pipeline(&brief, "brief.wgsl", "brief_batch")?,
            pool: Mutex::new(None),
        })
    }

    /// [`detect_and_compute`] on every frame (all the same size).
    pub fn detect_and_compute(
        &self,
        ctx: &GpuContext,
        frames: &[&GrayImage],
        nfeatures: usize,
    ) -> Result<OrbBatch> {
        let Some(first) = frames.first() else {
            return Ok(OrbBatch::default());
        };
        let (w, h) = (first.width, first.height);
        if let Some(i) = frames.iter().position(|f| f.width != w || f.height != h) {
            return Err(Error::Gpu(format!(
                "ORB batch: frame {i} is {}×{}, frame 0 is {w}×{h}; a batch holds one size",
                frames[i].width, frames[i].height
            )));
        }
        if w > 65535 || h > 65535 {
            return Err(Error::Gpu(format!(
                "ORB batch: {w}×{h} is above the shaders' 65535-pixel coordinates"
            )));
        }
        let layout = Layout::new(w, h, nfeatures);
        if !layout.used.iter().any(|&u| u) {
            // No level is large enough or asked for any keypoint: the CPU's answer.
            return Ok(OrbBatch {
                results: frames
                    .iter()
                    .map(|_| OrbResult {
                        keypoints: Vec::new(),
                        descriptors: Vec::new(),
                    })
                    .collect(),
                on_cpu: Vec::new(),
            });
        }
        let limit = ctx
            .limits
            .max_storage_buffer_binding_size
            .min(ctx.limits.max_buffer_size);
        let per_frame = layout.largest_per_frame();
        if per_frame > limit {
            return Err(Error::Gpu(format!(
                "ORB batch: a {w}×{h} frame needs {per_frame} B in one buffer, above the adapter's {limit} B storage binding limit"
            )));
        }
        let chunk = frames.len().min((limit / per_frame.max(1)) as usize).max(1);
        let key = PoolKey {
            width: w,
            height: h,
            nfeatures,
            frames: frames.len(),
            chunk,
        };
        let mut guard = self
            .pool
            .lock()
            .map_err(|_| Error::Gpu("ORB buffer pool poisoned by an earlier panic".into()))?;
        if guard.as_ref().map(|p| &p.key) != Some(&key) {
            *guard = Some(Pool::new(ctx, key, layout));
        }
        let Some(pool) = guard.as_ref() else {
            return Err(Error::Gpu("ORB buffer pool missing".into()));
        };
        let lay = &pool.layout;
        let nl = N_LEVELS;

        // Submission 1: pyramid → FAST → score cut → Harris → Harris cut → orientation.
        let mut enc = ctx.encoder("orb batch");
        let mut padded: Vec<u8> = Vec::new();
        for (c, group) in frames.chunks(chunk).enumerate() {
            let ch = &pool.chunks[c];
            for (k, img) in group.iter().enumerate() {
                let at = (k * lay.frame_words * 4) as u64;
                if img.data.len() % 4 == 0 {
                    ctx.queue.write_buffer(&ch.levels, at, &img.data);
                } else {
                    padded.clear();
                    padded.extend_from_slice(&img.data);
                    padded.resize(img.data.len().div_ceil(4) * 4, 0);
                    ctx.queue.write_buffer(&ch.levels, at, &padded);
                }
            }
            for (l, u) in ch.uniforms.iter().enumerate() {
                let mut lv = lay.levels[l];
                lv.frames = group.len() as u32;
                ctx.queue.write_buffer(u, 0, bytemuck::bytes_of(&lv));
            }
            enc.clear_buffer(&ch.counts, 0, None);
            let n = group.len() as u32;
            let resize_b: Vec<[(u32, &wgpu::Buffer); 4]> = (0..nl)
                .map(|l| {
                    [
                        (2, &pool.xtab),
                        (3, &pool.ytab),
                        (5, &ch.uniforms[l]),
                        (6, &ch.levels),
                    ]
                })
                .collect();
            let score_b: Vec<[(u32, &wgpu::Buffer); 3]> = (0..nl)
                .map(|l| [(1, &ch.levels), (2, &pool.scores), (4, &ch.uniforms[l])])
                .collect();
            let nms_b: Vec<[(u32, &wgpu::Buffer); 4]> = (0..nl)
                .map(|l| {
                    [
                        (2, &pool.scores),
                        (4, &ch.uniforms[l]),
                        (5, &ch.counts),
                        (6, &pool.corners),
                    ]
                })
                .collect();
            let rfast_b: Vec<[(u32, &wgpu::Buffer); 4]> = (0..nl)
                .map(|l| {
                    [
                        (0, &ch.uniforms[l]),
                        (1, &ch.counts),
                        (2, &pool.corners),
                        (3, &pool.scored),
                    ]
                })
                .collect();
            let harris_b: Vec<[(u32, &wgpu::Buffer); 4]> = (0..nl)
                .map(|l| {
                    [
                        (1, &ch.levels),
                        (4, &ch.uniforms[l]),
                        (5, &ch.counts),
                        (6, &pool.scored),
                    ]
                })
                .collect();
            let rharris_b: Vec<[(u32, &wgpu::Buffer); 4]> = (0..nl)
                .map(|l| {
                    [
                        (0, &ch.uniforms[l]),
                        (1, &ch.counts),
                        (3, &pool.scored),
                        (4, &ch.kept),
                    ]
                })
                .collect();
            let orient_b: Vec<[(u32, &wgpu::Buffer); 4]> = (0..nl)
                .map(|l| {
                    [
                        (1, &ch.levels),
                        (4, &ch.uniforms[l]),
                        (5, &ch.counts),
                        (6, &ch.kept),
                    ]
                })
                .collect();
            let mut steps: Vec<Step<'_>> = Vec::new();
            for l in 1..nl {
                let words = (lay.levels[l].width * lay.levels[l].height).div_ceil(4);
                steps.push(Step {
                    pipeline: &self.resize,
                    bindings: &resize_b[l],
                    groups: [words.div_ceil(64), n, 1],
                });
            }
            for l in (0..nl).filter(|&l| lay.used[l]) {
                let lv = &lay.levels[l];
                steps.push(Step {
                    pipeline: &self.fast_score,
                    bindings: &score_b[l],
                    groups: [lv.width.div_ceil(16), lv.height.div_ceil(16), n],
                });
                steps.push(Step {
                    pipeline: &self.fast_nms,
                    bindings: &nms_b[l],
                    groups: [
                        lv.x1.saturating_sub(lv.x0).div_ceil(16).max(1),
                        lv.y1.saturating_sub(lv.y0).div_ceil(16).max(1),
                        n,
                    ],
                });
                steps.push(Step {
                    pipeline: &self.retain_fast,
                    bindings: &rfast_b[l],
                    groups: [n, 1, 1],
                });
                steps.push(Step {
                    pipeline: &self.harris,
                    bindings: &harris_b[l],
                    groups: [POINT_GROUPS, n, 1],
                });
                steps.push(Step {
                    pipeline: &self.retain_harris,
                    bindings: &rharris_b[l],
                    groups: [n, 1, 1],
                });
                steps.push(Step {
                    pipeline: &self.orient,
                    bindings: &orient_b[l],
                    groups: [POINT_GROUPS, n, 1],
                });
            }
            ctx.encode(&mut enc, "orb batch", &steps);
        }
        // Everything kept comes back in one copy per chunk.
        let mut at = 0u64;
        let mut spans = Vec::with_capacity(pool.chunks.len());
        for ch in &pool.chunks {
            let counts_at = (STAGE_KEPT * ch.frames * nl * 4) as u64;
            let counts_len = (ch.frames * nl * 4) as u64;
            let kept_len = (ch.frames * lay.kept_per_frame * 12) as u64;
            enc.copy_buffer_to_buffer(&ch.counts, counts_at, &pool.staging_kept, at, counts_len);
            enc.copy_buffer_to_buffer(&ch.kept, 0, &pool.staging_kept, at + counts_len, kept_len);
            spans.push((at, counts_len, kept_len));
            at += counts_len + kept_len;
        }
        let raw = ctx.submit_and_map(enc, &pool.staging_kept, at)?;
        let words: &[u32] =
            bytemuck::try_cast_slice(&raw).map_err(|e| Error::Gpu(format!("ORB results: {e}")))?;

        // The kept keypoints in the CPU's order (scan order per level), their BRIEF points.
        let mut out: Vec<OrbResult> = Vec::with_capacity(frames.len());
        let mut brief: Vec<(Vec<GpuBriefPoint>, Vec<GpuImage>)> = Vec::new();
        let mut on_cpu = Vec::new();
        for (c, ch) in pool.chunks.iter().enumerate() {
            let (at, counts_len, _) = spans[c];
            let cw = &words[(at / 4) as usize..];
            let kept = &cw[(counts_len / 4) as usize..];
            let mut pts = Vec::new();
            let mut ims = Vec::new();
            for k in 0..ch.frames {
                let f = c * chunk + k;
                let mut kps = Vec::new();
                let mut overflow = false;
                for l in (0..nl).filter(|&l| lay.used[l]) {
                    let lv = &lay.levels[l];
                    let count = cw[k * nl + l] as usize;
                    if count > lv.kept_capacity as usize {
                        overflow = true;
                        break;
                    }
                    let first = 3 * (k * lay.kept_per_frame + lv.kept_base as usize);
                    let mut level: Vec<(LevelPoint, f32)> = (0..count)
                        .map(|i| {
                            let e = &kept[first + 3 * i..first + 3 * i + 3];
                            (
                                LevelPoint {
                                    x: e[0] & 0xffff,
                                    y: e[0] >> 16,
                                    response: f32::from_bits(e[1]),
                                },
                                f32::from_bits(e[2]),
                            )
                        })
                        .collect();
                    level.sort_by(|a, b| candidates_order(&a.0, &b.0));
                    for (p, angle) in level {
                        kps.push(level_keypoint(&p, angle, l));
                        ims.push(GpuImage {
                            base: (k * lay.frame_words) as u32 + lv.offset,
                            width: lv.width,
                        });
                    }
                }
                if overflow {
                    on_cpu.push(f);
                    ims.truncate(pts.len());
                    out.push(detect_and_compute(frames[f], nfeatures));
                    continue;
                }
                pts.extend(kps.iter().map(GpuBriefPoint::of));
                out.push(OrbResult {
                    keypoints: kps,
                    descriptors: Vec::new(),
                });
            }
            brief.push((pts, ims));
        }

        // Submission 2: every kept keypoint's descriptor, on the levels still on the GPU.
        let total: usize = brief.iter().map(|b| b.0.len()).sum();
        if total > 0 {
            let taps = crate::detect::orb::blur_taps();
            let mut enc = ctx.encoder("orb brief");
            let mut at = 0u64;
            let mut spans = Vec::new();
            for (ch, (pts, ims)) in pool.chunks.iter().zip(&brief) {
                if pts.is_empty() {
                    spans.push((at, 0u64));
                    continue;
                }
                let params = GpuBriefParams {
                    width: 0,
                    height: 0,
                    count: pts.len() as u32,
                    pad: 0,
                    taps: [
                        taps[0], taps[1], taps[2], taps[3], taps[4], taps[5], taps[6], 0.0,
                    ],
                };
                ctx.queue
                    .write_buffer(&ch.brief_params, 0, bytemuck::bytes_of(&params));
                ctx.queue
                    .write_buffer(&ch.points, 0, bytemuck::cast_slice(pts));
                ctx.queue
                    .write_buffer(&ch.images, 0, bytemuck::cast_slice(ims));
                ctx.encode(
                    &mut enc,
                    "orb brief",
                    &[Step {
                        pipeline: &self.brief,
                        bindings: &[
                            (0, &ch.brief_params),
                            (1, &ch.levels),
                            (2, &ch.points),
                            (3, &pool.pattern),
                            (4, &ch.desc),
                            (5, &ch.images),
                        ],
                        groups: [(pts.len() as u32).div_ceil(64), 1, 1],
                    }],
                );
                let len = pts.len() as u64 * 32;
                enc.copy_buffer_to_buffer(&ch.desc, 0, &pool.staging_desc, at, len);
                spans.push((at, len));
                at += len;
            }
            let raw = ctx.submit_and_map(enc, &pool.staging_desc, at)?;
            let mut descs = raw.chunks_exact(32).map(|c| {
                let mut d = [0u8; 32];
                d.copy_from_slice(c);
                d
            });
            for (f, r) in out.iter_mut().enumerate() {
                if on_cpu.contains(&f) {
                    continue;
                }
                r.descriptors = descs.by_ref().take(r.keypoints.len()).collect();
                if r.descriptors.len() != r.keypoints.len() {
                    return Err(Error::Gpu(format!(
                        "ORB batch: frame {f} got {} descriptors for {} keypoints",
                        r.descriptors.len(),
                        r.keypoints.len()
                    )));
                }
            }
        }
        drop(guard);
        Ok(OrbBatch {
            results: out,
            on_cpu,
        })
    }
}
