//! Where a batch lives on the GPU: each level of each frame and its lists in the shared
//! buffers ([`Layout`]), and the buffers themselves, pooled per batch shape ([`Pool`]).

use bytemuck::{Pod, Zeroable};

use crate::detect::orb::{fast_rect, level_quotas, level_used, PATTERN};
use crate::detect::pyramid::{coefficients, level_size, N_LEVELS};
use crate::gpu::brief::{GpuBriefParams, GpuBriefPoint};
use crate::gpu::GpuContext;

/// Counter stages (`STAGE_*` in orb_level.wgsl).
pub(super) const STAGES: usize = 3;
pub(super) const STAGE_KEPT: usize = 2;
/// Invocations per frame of the strided per-point passes (4 workgroups of 64).
pub(super) const POINT_GROUPS: u32 = 4;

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

/// Where every level of a frame, and its lists, sit.
#[derive(Debug, Clone)]
pub(super) struct Layout {
    pub(super) levels: Vec<GpuOrbLevel>,
    pub(super) used: Vec<bool>,
    pub(super) frame_words: usize,
    pub(super) list_per_frame: usize,
    pub(super) kept_per_frame: usize,
    pub(super) score_stride: usize,
    pub(super) xtab: Vec<u32>,
    pub(super) ytab: Vec<u32>,
}

impl Layout {
    pub(super) fn new(w: usize, h: usize, nfeatures: usize) -> Self {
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
            // Strict 3×3 maxima are never 8-adjacent: at most one in each 2×2 block.
            let capacity = if on {
                (x1 - x0).div_ceil(2) * (y1 - y0).div_ceil(2)
            } else {
                0
            };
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
    pub(super) fn largest_per_frame(&self) -> u64 {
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
pub(super) struct PoolKey {
    pub(super) width: usize,
    pub(super) height: usize,
    pub(super) nfeatures: usize,
    pub(super) frames: usize,
    pub(super) chunk: usize,
}

#[derive(Debug)]
pub(super) struct Chunk {
    pub(super) frames: usize,
    pub(super) uniforms: Vec<wgpu::Buffer>,
    pub(super) levels: wgpu::Buffer,
    pub(super) counts: wgpu::Buffer,
    pub(super) kept: wgpu::Buffer,
    pub(super) brief_params: wgpu::Buffer,
    pub(super) points: wgpu::Buffer,
    pub(super) images: wgpu::Buffer,
    pub(super) desc: wgpu::Buffer,
}

#[derive(Debug)]
pub(super) struct Pool {
    pub(super) key: PoolKey,
    pub(super) layout: Layout,
    pub(super) chunks: Vec<Chunk>,
    pub(super) scores: wgpu::Buffer,
    pub(super) corners: wgpu::Buffer,
    pub(super) scored: wgpu::Buffer,
    pub(super) xtab: wgpu::Buffer,
    pub(super) ytab: wgpu::Buffer,
    pub(super) pattern: wgpu::Buffer,
    pub(super) staging_kept: wgpu::Buffer,
    pub(super) staging_desc: wgpu::Buffer,
}

impl Pool {
    pub(super) fn new(ctx: &GpuContext, key: PoolKey, layout: Layout) -> Self {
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
