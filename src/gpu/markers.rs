//! Marker detection for a batch of frames on the GPU (`shaders/markers.wgsl`): every
//! frame uploaded once, four passes per chunk of frames, all chunks in one submission,
//! and only the detections come back.
//!
//! Parity contract with `src/detect/markers/` (`tests/parity_markers.rs`): the streak
//! response, the threshold and the peaks are integer arithmetic and bit-exact, so every
//! frame has the same detections in the same order with bit-identical scores; the
//! sub-pixel centres are refined in f32 (the CPU uses f64) and agree within
//! [`CENTRE_TOLERANCE_PX`]. A frame with more than [`CANDIDATE_SLOTS`] candidates above
//! its threshold (a saturated frame, not an ultrasound image) is flagged by the shader
//! and detected on the CPU instead; [`MarkerBatch::on_cpu`] lists those frames.
//!
//! Buffers are pooled in the kernel for the last batch shape (frame size and count), so
//! a stream of same-sized cycles allocates once.

use std::sync::Mutex;

use bytemuck::{Pod, Zeroable};

use crate::detect::markers::{
    detect_markers, peak_limit, reverb_period_px, Detection, MarkerParams, RefineWindow,
    StreakBoxes, MAX_CANDIDATES,
};
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, Step};
use crate::image::GrayView;

pub const SHADER: &str = include_str!("../../shaders/markers.wgsl");
/// Most markers per frame the shader returns (`MAX_OUT`).
pub const MAX_OUT: usize = MAX_CANDIDATES;
/// Words per frame in the results buffer (`OUT_WORDS`).
pub const OUT_WORDS: usize = 4 + 4 * MAX_OUT;
/// Most peaks refined per frame (`MAX_PEAKS`).
pub const MAX_PEAKS: usize = crate::detect::markers::MAX_PEAKS;
/// Most rows of a refinement window (`MAX_PROFILE`).
pub const MAX_PROFILE: usize = 256;
/// Candidate slots per frame.
pub const CANDIDATE_SLOTS: u32 = 16_384;
/// Stated tolerance between the f32 (GPU) and f64 (CPU) sub-pixel centres.
pub const CENTRE_TOLERANCE_PX: f64 = 1e-3;
/// `markers_columns` and `markers_rows` workgroup width; `markers_response` is 16 × 16;
/// `markers_select` 256.
pub const COLUMNS_WORKGROUP: u32 = 64;
pub const RESPONSE_WORKGROUP: u32 = 16;

/// Status word of a frame's results; the buffer is cleared to 0 (not finished) first.
const STATUS_OK: u32 = 1;
const STATUS_OVERFLOW: u32 = 2;

/// WGSL twin: `MarkerParams`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuMarkerParams {
    pub width: u32,
    pub height: u32,
    pub frames: u32,
    pub base: u32,
    pub words_per_frame: u32,
    pub capacity: u32,
    pub half: u32,
    pub gap: u32,
    pub flank: u32,
    pub tall: u32,
    pub lift: u32,
    pub sep_x: u32,
    pub sep_y: u32,
    pub centre_n: i32,
    pub flank_n: i32,
    pub denominator: i32,
    pub min_contrast: u32,
    pub peak_limit: u32,
    pub max_markers: u32,
    pub up_rows: u32,
    pub down_rows: u32,
    pub gap_rows: u32,
    pub reach: u32,
    pub radius_u: f32,
    pub radius_v: f32,
    pub period: f32,
    pub pad0: u32,
}

/// One batch's detections.
#[derive(Debug, Clone, Default)]
pub struct MarkerBatch {
    /// Per frame, strongest first (as [`detect_markers`]).
    pub detections: Vec<Vec<Detection>>,
    /// Per frame, the box-top pixel `(x, y)` of each detection's streak peak.
    pub peaks: Vec<Vec<(u32, u32)>>,
    /// Frames the shader flagged (too many candidates) and the CPU detected.
    pub on_cpu: Vec<usize>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct PoolKey {
    width: usize,
    height: usize,
    frames: usize,
    chunk: usize,
}

#[derive(Debug)]
struct Pool {
    key: PoolKey,
    /// Per chunk: parameters and pixels.
    params: Vec<wgpu::Buffer>,
    pixels: Vec<wgpu::Buffer>,
    columns: wgpu::Buffer,
    response: wgpu::Buffer,
    candidates: wgpu::Buffer,
    results: wgpu::Buffer,
    staging: wgpu::Buffer,
}

#[derive(Debug)]
pub struct MarkerKernel {
    columns: wgpu::ComputePipeline,
    rows: wgpu::ComputePipeline,
    response: wgpu::ComputePipeline,
    select: wgpu::ComputePipeline,
    pool: Mutex<Option<Pool>>,
}

impl MarkerKernel {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let m = ctx.shader("markers.wgsl", SHADER)?;
        Ok(MarkerKernel {
            columns: ctx.pipeline(&m, "markers.wgsl", "markers_columns")?,
            rows: ctx.pipeline(&m, "markers.wgsl", "markers_rows")?,
            response: ctx.pipeline(&m, "markers.wgsl", "markers_response")?,
            select: ctx.pipeline(&m, "markers.wgsl", "markers_select")?,
            pool: Mutex::new(None),
        })
    }

    /// [`detect_markers`] on every frame (all the same size), in one submission.
    ///
    /// The frames are owned images or borrowed views (a frame in shared memory): each is
    /// uploaded from where it lies.
    pub fn detect<'a, F: Copy + Into<GrayView<'a>>>(
        &self,
        ctx: &GpuContext,
        frames: &[F],
        p: &MarkerParams,
    ) -> Result<MarkerBatch> {
        let frames: Vec<GrayView<'a>> = frames.iter().map(|&f| f.into()).collect();
        let Some(first) = frames.first() else {
            return Ok(MarkerBatch::default());
        };
        let (w, h) = (first.width, first.height);
        if let Some(i) = frames.iter().position(|f| f.width != w || f.height != h) {
            return Err(Error::Gpu(format!(
                "marker batch: frame {i} is {}×{}, frame 0 is {w}×{h}; a batch holds one size",
                frames[i].width, frames[i].height
            )));
        }
        let b = StreakBoxes::of(p);
        if !b.fits(w, h) {
            // The CPU's answer without running anything: no box fits, no response.
            return Ok(MarkerBatch {
                detections: vec![Vec::new(); frames.len()],
                peaks: vec![Vec::new(); frames.len()],
                on_cpu: Vec::new(),
            });
        }
        let win = RefineWindow::of(p);
        if win.up + win.down + 1 > MAX_PROFILE {
            return Err(Error::Gpu(format!(
                "a {:.1} px marker radius needs a {}-row refinement window, above the shader's {MAX_PROFILE}",
                p.radius_px[1],
                win.up + win.down + 1
            )));
        }
        if p.max_markers > MAX_OUT {
            return Err(Error::Gpu(format!(
                "the GPU marker detector returns at most {MAX_OUT} markers per frame, {} asked",
                p.max_markers
            )));
        }
        let den = b.denominator();
        if den.saturating_mul(256) > i32::MAX as i64 {
            return Err(Error::Gpu(format!(
                "a {:.1}×{:.1} px marker radius needs response sums beyond the shader's 32-bit integers",
                p.radius_px[0], p.radius_px[1]
            )));
        }
        if 255 * (b.tall as u64) * (w as u64) > u32::MAX as u64 {
            return Err(Error::Gpu(format!(
                "a {w} px wide frame with {}-row boxes overflows the shader's 32-bit row sums",
                b.tall
            )));
        }
        let plane = (w * h * 4) as u64;
        let limit = ctx
            .limits
            .max_storage_buffer_binding_size
            .min(ctx.limits.max_buffer_size);
        if plane > limit {
            return Err(Error::Gpu(format!(
                "a {w}×{h} frame needs {plane} B of responses, above the adapter's {limit} B storage binding limit"
            )));
        }
        let slots_limit = (limit / (CANDIDATE_SLOTS as u64 * 4)).max(1);
        let chunk = frames
            .len()
            .min((limit / plane) as usize)
            .min(slots_limit as usize)
            .max(1);
        let key = PoolKey {
            width: w,
            height: h,
            frames: frames.len(),
            chunk,
        };
        let words_per_frame = (w * h).div_ceil(4);
        let mut guard = self
            .pool
            .lock()
            .map_err(|_| Error::Gpu("marker buffer pool poisoned by an earlier panic".into()))?;
        if guard.as_ref().map(|pl| pl.key) != Some(key) {
            *guard = Some(Pool::new(ctx, key, words_per_frame));
        }
        let Some(pool) = guard.as_ref() else {
            return Err(Error::Gpu("marker buffer pool missing".into()));
        };

        let mut enc = ctx.encoder("markers");
        enc.clear_buffer(&pool.results, 0, None);
        let mut padded: Vec<u8> = Vec::new();
        for (c, group) in frames.chunks(chunk).enumerate() {
            let params = GpuMarkerParams {
                width: w as u32,
                height: h as u32,
                frames: group.len() as u32,
                base: (c * chunk) as u32,
                words_per_frame: words_per_frame as u32,
                capacity: CANDIDATE_SLOTS,
                half: b.half as u32,
                gap: b.gap as u32,
                flank: b.flank as u32,
                tall: b.tall as u32,
                lift: b.lift as u32,
                sep_x: b.sep_x as u32,
                sep_y: b.sep_y as u32,
                centre_n: b.centre_n() as i32,
                flank_n: b.flank_n() as i32,
                denominator: den as i32,
                min_contrast: p.min_contrast,
                peak_limit: peak_limit(p.max_markers) as u32,
                max_markers: p.max_markers as u32,
                up_rows: win.up as u32,
                down_rows: win.down as u32,
                gap_rows: win.gap as u32,
                reach: win.reach as u32,
                radius_u: p.radius_px[0] as f32,
                radius_v: p.radius_px[1] as f32,
                period: reverb_period_px(p) as f32,
                pad0: 0,
            };
            ctx.queue
                .write_buffer(&pool.params[c], 0, bytemuck::bytes_of(&params));
            // The GPU reads the bytes as little-endian words: the frame's own bytes, each
            // frame padded to a whole word.
            for (k, img) in group.iter().enumerate() {
                let at = (k * words_per_frame * 4) as u64;
                if img.data.len() % 4 == 0 {
                    ctx.queue.write_buffer(&pool.pixels[c], at, img.data);
                } else {
                    padded.clear();
                    padded.extend_from_slice(img.data);
                    padded.resize(words_per_frame * 4, 0);
                    ctx.queue.write_buffer(&pool.pixels[c], at, &padded);
                }
            }
            let n = group.len() as u32;
            let bind = [
                (0, &pool.params[c]),
                (1, &pool.pixels[c]),
                (2, &pool.columns),
                (3, &pool.response),
                (4, &pool.candidates),
                (5, &pool.results),
            ];
            ctx.encode(
                &mut enc,
                "markers",
                &[
                    Step {
                        pipeline: &self.columns,
                        bindings: &[bind[0], bind[1], bind[2]],
                        groups: [(w as u32).div_ceil(COLUMNS_WORKGROUP), n, 1],
                    },
                    Step {
                        pipeline: &self.rows,
                        bindings: &[bind[0], bind[2]],
                        groups: [((h - b.tall + 1) as u32).div_ceil(COLUMNS_WORKGROUP), n, 1],
                    },
                    Step {
                        pipeline: &self.response,
                        bindings: &[bind[0], bind[2], bind[3]],
                        groups: [
                            (w as u32).div_ceil(RESPONSE_WORKGROUP),
                            (h as u32).div_ceil(RESPONSE_WORKGROUP),
                            n,
                        ],
                    },
                    Step {
                        pipeline: &self.select,
                        bindings: &[bind[0], bind[1], bind[3], bind[4], bind[5]],
                        groups: [n, 1, 1],
                    },
                ],
            );
        }
        let size = (frames.len() * OUT_WORDS * 4) as u64;
        let raw = ctx.submit_and_read(enc, &pool.results, &pool.staging, size)?;
        drop(guard);
        let words: &[u32] = bytemuck::try_cast_slice(&raw)
            .map_err(|e| Error::Gpu(format!("marker results: {e}")))?;

        let mut out = MarkerBatch::default();
        for (f, img) in frames.iter().enumerate() {
            let r = &words[f * OUT_WORDS..(f + 1) * OUT_WORDS];
            match r[0] {
                STATUS_OK => {}
                STATUS_OVERFLOW => {
                    out.on_cpu.push(f);
                    out.detections.push(detect_markers(*img, p));
                    out.peaks.push(Vec::new());
                    continue;
                }
                s => {
                    return Err(Error::Gpu(format!(
                        "marker results: frame {f} has status {s}; the shader did not finish it"
                    )))
                }
            }
            let count = (r[1] as usize).min(MAX_OUT);
            let mut dets = Vec::with_capacity(count);
            let mut peaks = Vec::with_capacity(count);
            for k in 0..count {
                let d = &r[4 + 4 * k..8 + 4 * k];
                let (u, v) = (f32::from_bits(d[0]) as f64, f32::from_bits(d[1]) as f64);
                if !(u.is_finite() && v.is_finite()) {
                    continue;
                }
                dets.push(Detection {
                    u,
                    v,
                    score: d[2] as i32 as f64 / den as f64,
                });
                peaks.push((d[3] % w as u32, d[3] / w as u32));
            }
            out.detections.push(dets);
            out.peaks.push(peaks);
        }
        Ok(out)
    }
}

impl Pool {
    fn new(ctx: &GpuContext, key: PoolKey, words_per_frame: usize) -> Self {
        let chunks = key.frames.div_ceil(key.chunk);
        let plane = (key.width * key.height * 4) as u64;
        let copy_dst = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST;
        let buffer = |label: &str, size: u64, usage: wgpu::BufferUsages| {
            ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size,
                usage,
                mapped_at_creation: false,
            })
        };
        let results_size = (key.frames * OUT_WORDS * 4) as u64;
        Pool {
            key,
            params: (0..chunks)
                .map(|_| {
                    buffer(
                        "marker params",
                        std::mem::size_of::<GpuMarkerParams>() as u64,
                        wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                    )
                })
                .collect(),
            pixels: (0..chunks)
                .map(|_| {
                    buffer(
                        "marker pixels",
                        (key.chunk * words_per_frame * 4) as u64,
                        copy_dst,
                    )
                })
                .collect(),
            columns: ctx.scratch("marker columns", plane * key.chunk as u64, false),
            response: ctx.scratch("marker responses", plane * key.chunk as u64, false),
            candidates: ctx.scratch(
                "marker candidates",
                CANDIDATE_SLOTS as u64 * 4 * key.chunk as u64,
                false,
            ),
            results: buffer(
                "marker results",
                results_size,
                copy_dst | wgpu::BufferUsages::COPY_SRC,
            ),
            staging: ctx.staging(results_size),
        }
    }
}
