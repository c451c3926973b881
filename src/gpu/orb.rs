//! ORB for a batch of frames on the GPU: every frame's pixels uploaded once, the whole
//! pyramid, FAST, both `retainBest` cuts, Harris and the orientation for every frame and
//! level in one submission; the descriptors in a second. Between the two only the kept
//! keypoints come back: BRIEF samples at `round(x·cos θ − y·sin θ)` with cos and sin
//! computed in f64 as OpenCV does (`detect::orb::angle_cos_sin`), which no GPU
//! reproduces bit for bit, so the host computes them for the kept keypoints (a few
//! hundred numbers per frame) and the levels stay on the GPU for the second submission.
//!
//! Parity contract with `src/detect/orb.rs` (`tests/parity_orb.rs`): the pyramid, FAST,
//! the score cut and the descriptors are exact; Harris is within the tolerance of
//! `src/gpu/harris.rs`, so the Harris cut can differ from the CPU's only where two
//! responses within that tolerance straddle the cut. On the OpenCV goldens the keypoints
//! and descriptors equal the CPU's (= OpenCV's). A frame whose kept keypoints overflow
//! their slots (more than `2·quota + 16` ties at the Harris cut) is computed on the CPU;
//! [`OrbBatch::on_cpu`] lists those frames.

use std::sync::Mutex;

use bytemuck::{Pod, Zeroable};

use crate::detect::orb::{
    candidates_order, detect_and_compute, fast_rect, level_keypoint, level_quotas, level_used,
    LevelPoint, OrbResult, PATTERN,
};
use crate::detect::pyramid::{coefficients, level_size, N_LEVELS};
use crate::error::{Error, Result};
use crate::gpu::brief::{GpuBriefParams, GpuBriefPoint};
use crate::gpu::{GpuContext, Step};
use crate::image::GrayImage;

/// `shaders/retain.wgsl` with the shared `orb_level.wgsl`.
pub const RETAIN_SHADER: &str = concat!(
    include_str!("../../shaders/retain.wgsl"),
    include_str!("../../shaders/orb_level.wgsl")
);

/// Counter stages (`STAGE_*` in orb_level.wgsl).
const STAGES: usize = 3;
const STAGE_KEPT: usize = 2;
/// Invocations per frame of the strided per-point passes (4 workgroups of 64).
const POINT_GROUPS: u32 = 4;

/// WGSL twin: `OrbLevel` (shaders/orb_level.wgsl).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, Pod, Zeroable)]
pub struct GpuOrbLevel {
    pub frames: u32,
    pub frame_words: u32,
    pub level: u32,
    pub threshold: u32,
    pub width: u32,
    pub height: u32,
    pub offset: u32,
    pub src_offset: u32,
    pub src_width: u32,
    pub src_height: u32,
    pub quota: u32,
    pub list_per_frame: u32,
    pub list_base: u32,
    pub capacity: u32,
    pub kept_per_frame: u32,
    pub kept_base: u32,
    pub kept_capacity: u32,
    pub x0: u32,
    pub y0: u32,
    pub x1: u32,
    pub y1: u32,
    pub xtab_base: u32,
    pub ytab_base: u32,
    pub score_stride: u32,
}

/// WGSL twin: `Image` (shaders/brief.wgsl).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, Pod, Zeroable)]
pub struct GpuImage {
    pub base: u32,
    pub width: u32,
}

/// One batch's results.
#[derive(Debug, Clone, Default)]
pub struct OrbBatch {
    /// Per frame, as [`detect_and_compute`].
    pub results: Vec<OrbResult>,
    /// Frames whose kept keypoints overflowed their slots and ran on the CPU.
    pub on_cpu: Vec<usize>,
}

/// Where every level of a frame, and its lists, sit.
#[derive(Debug, Clone)]
struct Layout {
    levels: Vec<GpuOrbLevel>,
    used: Vec<bool>,
    frame_words: usize,
    list_per_frame: usize,
    kept_per_frame: usize,
    score_stride: usize,
    xtab: Vec<u32>,
    ytab: Vec<u32>,
}

impl Layout {
    fn new(w: usize, h: usize, nfeatures: usize) -> Self {
        let quotas = level_quotas(nfeatures);
        let mut levels = Vec::with_capacity(N_LEVELS);
        let mut used = Vec::with_capacity(N_LEVELS);
        let (mut offset, mut list, mut kept) = (0usize, 0usize, 0usize);
        let (mut xtab, mut ytab) = (Vec::new(), Vec::new());
        let (mut pw, mut ph, mut poff) = (w, h, 0usize);
        for (l, &quota) in quotas.iter().enumerate() {
            let (lw, lh) = if l == 0 {
                (w, h)
            } else {
                let (a, b) = level_size(w, h, l);
                (a.max(1), b.max(1))
            };
            let on = level_used(quota, lw, lh);
            let (x0, y0, x1, y1) = if on { fast_rect(lw, lh) } else { (0, 0, 0, 0) };
            let capacity = if on { lw * lh / 4 + 1 } else { 0 };
            let kept_capacity = if on { 2 * quota + 16 } else { 0 };
            let (xb, yb) = (xtab.len() / 3, ytab.len() / 3);
            if l > 0 {
                for (i, a, b) in coefficients(pw, lw) {
                    xtab.extend([i as u32, a, b]);
                }
                for (i, a, b) in coefficients(ph, lh) {
                    ytab.extend([i as u32, a, b]);
                }
            }
            levels.push(GpuOrbLevel {
                level: l as u32,
                threshold: crate::detect::fast::FAST_THRESHOLD as u32,
                width: lw as u32,
                height: lh as u32,
                offset: offset as u32,
                src_offset: poff as u32,
                src_width: pw as u32,
                src_height: ph as u32,
                quota: quota as u32,
                list_base: list as u32,
                capacity: capacity as u32,
                kept_base: kept as u32,
                kept_capacity: kept_capacity as u32,
                x0: x0.max(3) as u32,
                y0: y0.max(3) as u32,
                x1: x1.min(lw.saturating_sub(3)) as u32,
                y1: y1.min(lh.saturating_sub(3)) as u32,
                xtab_base: xb as u32,
                ytab_base: yb as u32,
                ..Default::default()
            });
            used.push(on);
            (pw, ph, poff) = (lw, lh, offset);
            offset += (lw * lh).div_ceil(4);
            list += capacity;
            kept += kept_capacity;
        }
        for lv in &mut levels {
            lv.frame_words = offset as u32;
            lv.list_per_frame = list as u32;
            lv.kept_per_frame = kept as u32;
            lv.score_stride = (w * h) as u32;
        }
        Layout {
            levels,
            used,
            frame_words: offset,
            list_per_frame: list,
            kept_per_frame: kept,
            score_stride: w * h,
            xtab,
            ytab,
        }
    }

    /// The most bytes one frame needs in any one buffer.
    fn largest_per_frame(&self) -> u64 {
        [
            self.frame_words * 4,
            self.score_stride * 4,
            self.list_per_frame * 8,
            self.kept_per_frame * 12,
        ]
        .into_iter()
        .max()
        .unwrap_or(0) as u64
    }
}

#[derive(Debug, Clone, PartialEq)]
struct PoolKey {
    width: usize,
    height: usize,
    nfeatures: usize,
    frames: usize,
    chunk: usize,
}

#[derive(Debug)]
struct Chunk {
    frames: usize,
    uniforms: Vec<wgpu::Buffer>,
    levels: wgpu::Buffer,
    counts: wgpu::Buffer,
    kept: wgpu::Buffer,
    brief_params: wgpu::Buffer,
    points: wgpu::Buffer,
    images: wgpu::Buffer,
    desc: wgpu::Buffer,
}

#[derive(Debug)]
struct Pool {
    key: PoolKey,
    layout: Layout,
    chunks: Vec<Chunk>,
    scores: wgpu::Buffer,
    corners: wgpu::Buffer,
    scored: wgpu::Buffer,
    xtab: wgpu::Buffer,
    ytab: wgpu::Buffer,
    pattern: wgpu::Buffer,
    staging_kept: wgpu::Buffer,
    staging_desc: wgpu::Buffer,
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
        let raw = submit_and_map(ctx, enc, &pool.staging_kept, at)?;
        let words: &[u32] =
            bytemuck::try_cast_slice(&raw).map_err(|e| Error::Gpu(format!("ORB results: {e}")))?;

        // The kept keypoints in the CPU's order (scan order per level), their BRIEF points.
        let mut out: Vec<Option<OrbResult>> = Vec::with_capacity(frames.len());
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
                    out.push(Some(detect_and_compute(frames[f], nfeatures)));
                    continue;
                }
                pts.extend(kps.iter().map(GpuBriefPoint::of));
                out.push(Some(OrbResult {
                    keypoints: kps,
                    descriptors: Vec::new(),
                }));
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
            let raw = submit_and_map(ctx, enc, &pool.staging_desc, at)?;
            let mut descs = raw.chunks_exact(32).map(|c| {
                let mut d = [0u8; 32];
                d.copy_from_slice(c);
                d
            });
            for (f, r) in out.iter_mut().enumerate() {
                if on_cpu.contains(&f) {
                    continue;
                }
                if let Some(r) = r {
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
        }
        drop(guard);
        Ok(OrbBatch {
            results: out.into_iter().flatten().collect(),
            on_cpu,
        })
    }
}

/// Submits `enc` and maps the first `size` bytes of `staging` (already copied into by
/// `enc`).
fn submit_and_map(
    ctx: &GpuContext,
    enc: wgpu::CommandEncoder,
    staging: &wgpu::Buffer,
    size: u64,
) -> Result<Vec<u8>> {
    ctx.queue.submit([enc.finish()]);
    ctx.map_read(staging, size)
}

impl Pool {
    fn new(ctx: &GpuContext, key: PoolKey, layout: Layout) -> Self {
        let storage = wgpu::BufferUsages::STORAGE;
        let dst = wgpu::BufferUsages::COPY_DST;
        let src = wgpu::BufferUsages::COPY_SRC;
        let buffer = |label: &str, size: u64, usage: wgpu::BufferUsages| {
            ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: size.max(16),
                usage,
                mapped_at_creation: false,
            })
        };
        let lay = &layout;
        let mut chunks = Vec::new();
        let mut left = key.frames;
        let (mut kept_total, mut desc_total) = (0u64, 0u64);
        while left > 0 {
            let n = left.min(key.chunk);
            left -= n;
            let kept_len = (n * lay.kept_per_frame * 12) as u64;
            kept_total += (STAGES * n * N_LEVELS * 4) as u64 + kept_len;
            let points = (n * lay.kept_per_frame) as u64;
            desc_total += points * 32;
            chunks.push(Chunk {
                frames: n,
                uniforms: (0..N_LEVELS)
                    .map(|_| {
                        buffer(
                            "orb level",
                            std::mem::size_of::<GpuOrbLevel>() as u64,
                            wgpu::BufferUsages::UNIFORM | dst,
                        )
                    })
                    .collect(),
                levels: buffer(
                    "orb levels",
                    (n * lay.frame_words * 4) as u64,
                    storage | dst,
                ),
                counts: buffer(
                    "orb counts",
                    (STAGES * n * N_LEVELS * 4) as u64,
                    storage | dst | src,
                ),
                kept: buffer("orb kept", kept_len, storage | src),
                brief_params: buffer(
                    "brief params",
                    std::mem::size_of::<GpuBriefParams>() as u64,
                    wgpu::BufferUsages::UNIFORM | dst,
                ),
                points: buffer(
                    "brief points",
                    points * std::mem::size_of::<GpuBriefPoint>() as u64,
                    storage | dst,
                ),
                images: buffer(
                    "brief images",
                    points * std::mem::size_of::<GpuImage>() as u64,
                    storage | dst,
                ),
                desc: buffer("brief descriptors", points * 32, storage | src),
            });
        }
        let pattern: Vec<[i32; 4]> = PATTERN.iter().map(|p| p.map(|v| v as i32)).collect();
        let chunk = key.chunk as u64;
        Pool {
            scores: buffer("orb scores", chunk * lay.score_stride as u64 * 4, storage),
            corners: buffer(
                "orb corners",
                chunk * lay.list_per_frame as u64 * 8,
                storage,
            ),
            scored: buffer("orb scored", chunk * lay.list_per_frame as u64 * 8, storage),
            xtab: ctx.upload("orb xtab", bytemuck::cast_slice(&pad(&lay.xtab)), storage),
            ytab: ctx.upload("orb ytab", bytemuck::cast_slice(&pad(&lay.ytab)), storage),
            pattern: ctx.upload("orb pattern", bytemuck::cast_slice(&pattern), storage),
            staging_kept: ctx.staging(kept_total.max(16)),
            staging_desc: ctx.staging(desc_total.max(16)),
            chunks,
            key,
            layout,
        }
    }
}

/// A table with at least one entry (an empty storage binding is invalid).
fn pad(v: &[u32]) -> Vec<u32> {
    if v.is_empty() {
        vec![0; 4]
    } else {
        v.to_vec()
    }
}
