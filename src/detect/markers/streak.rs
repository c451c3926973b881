//! Steps 1 and 2 of the detector ([`super`]): the streak response from an integral
//! image, its robust threshold, and the candidates left by non-maximum suppression. Uses
//! the detector's parameters and the image only.

use super::MarkerParams;
use crate::image::GrayView;

/// The refinement looks this many ball radii above a candidate's box for the top of its
/// echo (a comet tail can be brighter deep down than at its top), and one ball's echo
/// and tail are one candidate over this height: twelve reverberations reach 6.3 radii.
pub const SEARCH_UP_RADII: f64 = 7.0;

/// Height of the response's boxes, ball radii: the echo of the near surface, with or
/// without a comet tail below it.
pub const BOX_RADII: f64 = 0.25;

/// Box sizes of the streak response and of the suppression window, in pixels. The CPU
/// detector and `shaders/markers.wgsl` both take them from here.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreakBoxes {
    /// Centre box half-width (the box is `2·half + 1` wide).
    pub half: usize,
    /// Offset from the centre column to the inner edge of each flank.
    pub gap: usize,
    /// Flank width.
    pub flank: usize,
    /// Height of every box.
    pub tall: usize,
    /// Rows from the box above's top down to the centre box's top (the box above ends
    /// half a radius over the centre box).
    pub lift: usize,
    /// A stronger peak hides those within `sep_x` columns, from `tall` rows above it to
    /// `sep_y` below ([`StreakBoxes::hides`]).
    pub sep_x: usize,
    pub sep_y: usize,
}

impl StreakBoxes {
    pub fn of(p: &MarkerParams) -> Self {
        let tall = (p.radius_px[1] * BOX_RADII).round().max(2.0) as usize;
        StreakBoxes {
            half: (p.radius_px[0] * 0.5).round().max(1.0) as usize,
            gap: (p.radius_px[0] * 1.2).round().max(2.0) as usize,
            flank: (p.radius_px[0]).round().max(1.0) as usize,
            tall,
            lift: tall + (0.5 * p.radius_px[1]).round().max(1.0) as usize,
            sep_x: (2.0 * p.radius_px[0]).ceil().max(0.0) as usize,
            // One ball's echo and comet tail are one candidate.
            sep_y: (SEARCH_UP_RADII * p.radius_px[1])
                .ceil()
                .max(2.0 * tall as f64) as usize,
        }
    }

    /// Pixels of the centre box.
    pub fn centre_n(&self) -> i64 {
        ((2 * self.half + 1) * self.tall) as i64
    }

    /// Pixels of one flank.
    pub fn flank_n(&self) -> i64 {
        (self.flank * self.tall) as i64
    }

    /// The response is kept as the integer `centre_sum · flank_n − flank_sum · centre_n`;
    /// dividing by this gives grey levels.
    pub fn denominator(&self) -> i64 {
        self.centre_n() * self.flank_n()
    }

    /// Columns from the centre to the outer edge of a flank.
    pub fn reach(&self) -> usize {
        self.gap + self.flank
    }

    /// Whether the stronger peak `q` hides `c`: `c` within `sep_x` columns and from
    /// `tall` rows above `q` to `sep_y` rows below it (the comet tail under an echo). A
    /// weaker peak further up is kept: an echo above a brighter structure (a tail, a
    /// tissue layer) is not lost to it.
    pub fn hides(&self, q: &Peak, c: &Peak) -> bool {
        // `within` on whole pixels, in integers.
        c.x.abs_diff(q.x) <= self.sep_x && c.y + self.tall >= q.y && c.y <= q.y + self.sep_y
    }

    /// Whether an offset `(du, dv)` from a stronger peak or centre lies in its window:
    /// within `sep_x` columns, from `tall` rows above to `sep_y` below.
    pub fn within(&self, du: f64, dv: f64) -> bool {
        du.abs() <= self.sep_x as f64 && dv >= -(self.tall as f64) && dv <= self.sep_y as f64
    }

    /// Whether the boxes fit in a `w × h` frame at all.
    pub fn fits(&self, w: usize, h: usize) -> bool {
        w > 2 * self.reach() + 1 && h > self.tall + self.lift
    }
}

/// Every `SAMPLE_STRIDE`-th pixel (row-major index) enters the robust statistics.
pub const SAMPLE_STRIDE: usize = 7;
/// Histogram bins of the response in whole grey levels, `[-256, 256)`.
pub const RESPONSE_BINS: usize = 512;
/// The threshold is the median plus `MAD_SCALE_E4 / 10⁴` MADs (3 × 1.4826: three
/// standard deviations of a Gaussian; with tissue above the balls a dim echo sits
/// within four of the speckle's tail, and the curve's spacings, not the threshold, tell
/// balls from speckle).
pub const MAD_SCALE_E4: i64 = 44_478;

/// The streak response numerators (see [`StreakBoxes::denominator`]); zero where the
/// boxes leave the image. Integer sums only, so the GPU twin is exact.
///
/// At box top `(x, y)`: the centre box's mean minus the brightest of three neighbours'
/// means — the two flanks at the same depth, and the box of the centre's size
/// [`StreakBoxes::lift`] rows higher. A horizontal line (skin, gel boundary) fails the
/// flanks, a one-sided edge fails one flank, a comet tail below its top fails the box
/// above; a ball's echo is brighter than all three whatever lies around it.
pub fn streak_response<'a>(img: impl Into<GrayView<'a>>, b: &StreakBoxes) -> Vec<i64> {
    let img: GrayView<'_> = img.into();
    let (w, h) = (img.width, img.height);
    let mut r = vec![0i64; w * h];
    if !b.fits(w, h) {
        return r;
    }
    // Row by row: the column sums over `tall` rows from this row (updated incrementally)
    // and their running sums along the row, kept for every row; then every box sum from
    // two of those.
    let stride = w + 1;
    let rows = h - b.tall;
    let mut run = vec![0i64; rows * stride];
    let mut col: Vec<i64> = (0..w)
        .map(|x| (0..b.tall).map(|y| img.data[y * w + x] as i64).sum())
        .collect();
    for y in 0..rows {
        if y > 0 {
            let (add, sub) = (
                &img.data[(y + b.tall - 1) * w..][..w],
                &img.data[(y - 1) * w..][..w],
            );
            for x in 0..w {
                col[x] += add[x] as i64 - sub[x] as i64;
            }
        }
        let out = &mut run[y * stride..(y + 1) * stride];
        for x in 0..w {
            out[x + 1] = out[x] + col[x];
        }
    }
    let (cn, fn_) = (b.centre_n(), b.flank_n());
    let reach = b.reach();
    for y in b.lift..rows {
        let here = &run[y * stride..(y + 1) * stride];
        let over = &run[(y - b.lift) * stride..(y - b.lift + 1) * stride];
        let boxed = |row: &[i64], x0: usize, x1: usize| row[x1 + 1] - row[x0];
        let out = &mut r[y * w..(y + 1) * w];
        for x in reach..w - reach {
            let c = boxed(here, x - b.half, x + b.half);
            let left = boxed(here, x - reach, x - b.gap - 1);
            let right = boxed(here, x + b.gap + 1, x + reach);
            let above = boxed(over, x - b.half, x + b.half);
            out[x] = c * fn_ - (left.max(right) * cn).max(above * fn_);
        }
    }
    r
}

/// The response's grey-level bin (floor), clamped into the histogram.
pub fn response_bin(num: i64, denominator: i64) -> usize {
    (num.div_euclid(denominator) + 256).clamp(0, RESPONSE_BINS as i64 - 1) as usize
}

/// The candidate threshold in whole grey levels from the sampled histogram: median `m`
/// (the sample at sorted index n/2), MAD `d` (same rank of |bin − m|), and
/// `m + max(⌈11.8608·d⌉, min_contrast)`. A candidate's response must exceed it.
pub fn threshold_from_histogram(hist: &[u32], min_contrast: u32) -> i64 {
    let n: u64 = hist.iter().map(|&c| c as u64).sum();
    let rank = n / 2;
    let mut cum = 0u64;
    let mut med = 0usize;
    for (b, &c) in hist.iter().enumerate() {
        cum += c as u64;
        if cum > rank {
            med = b;
            break;
        }
    }
    let mut cum = 0u64;
    let mut mad = 0usize;
    for d in 0..hist.len() {
        let lo = if d > 0 && d <= med { hist[med - d] } else { 0 };
        let hi = hist.get(med + d).copied().unwrap_or(0);
        cum += if d == 0 { hi as u64 } else { (lo + hi) as u64 };
        if cum > rank {
            mad = d;
            break;
        }
    }
    let spread = (mad as i64 * MAD_SCALE_E4 + 9_999) / 10_000;
    // Responses never reach 256 grey levels: clamping keeps `threshold · denominator` small.
    (med as i64 - 256 + spread.max(min_contrast as i64)).min(256)
}

/// The sampled histogram of a response map.
pub fn response_histogram(resp: &[i64], denominator: i64) -> Vec<u32> {
    let mut hist = vec![0u32; RESPONSE_BINS];
    for &r in resp.iter().step_by(SAMPLE_STRIDE) {
        hist[response_bin(r, denominator)] += 1;
    }
    hist
}

/// A streak candidate: response numerator and the pixel of its box top.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Peak {
    pub response: i64,
    pub x: usize,
    pub y: usize,
}

/// Candidates above the threshold, strongest first (ties: lower row, then lower column),
/// greedily suppressed over the separation window; at most `limit`.
pub fn streak_peaks<'a>(img: impl Into<GrayView<'a>>, p: &MarkerParams, limit: usize) -> Vec<Peak> {
    let img: GrayView<'_> = img.into();
    let b = StreakBoxes::of(p);
    let den = b.denominator();
    let threshold = |hist: &[u32]| threshold_from_histogram(hist, p.min_contrast) * den;
    let mut cands = if super::sweep::fits_i32(&b, img.width) {
        super::sweep::candidates(img, &b, threshold)
    } else {
        reference_candidates(img, &b, threshold)
    };
    strongest_first(&mut cands, img.width, img.height);
    suppress(&b, cands, limit)
}

/// Sorts peaks strongest first, ties by row, then column: box tops are distinct, so the
/// order is total and an unstable sort gives it. Where every response fits an `i32` and
/// the frame is at most 2^16 pixels a side (the sweep's candidates always are), a peak
/// is sorted as one `u64` (the response's complement over the row over the column),
/// compared in one instruction where the tuple takes three.
fn strongest_first(c: &mut Vec<Peak>, w: usize, h: usize) {
    let packed =
        w <= 1 << 16 && h <= 1 << 16 && c.iter().all(|p| i32::try_from(p.response).is_ok());
    if !packed {
        c.sort_unstable_by_key(|c| (std::cmp::Reverse(c.response), c.y, c.x));
        return;
    }
    // Order-preserving: i32 → u32 by flipping the sign bit; strongest first by the
    // complement.
    let key = |p: &Peak| {
        let r = !((p.response as i32 as u32) ^ 0x8000_0000);
        (r as u64) << 32 | (p.y as u64) << 16 | p.x as u64
    };
    let mut keys: Vec<u64> = c.iter().map(key).collect();
    keys.sort_unstable();
    c.clear();
    c.extend(keys.iter().map(|&k| Peak {
        response: ((!(k >> 32) as u32) ^ 0x8000_0000) as i32 as i64,
        x: (k & 0xFFFF) as usize,
        y: (k >> 16 & 0xFFFF) as usize,
    }));
}

/// Greedy suppression of candidates sorted strongest first: each kept unless a kept one
/// [`StreakBoxes::hides`] it, at most `limit`. The kept are filed by column in bins
/// `sep_x + 1` wide, so a candidate is compared with those of its own bin and the two
/// beside it only (no other can be within `sep_x` columns).
fn suppress(b: &StreakBoxes, cands: Vec<Peak>, limit: usize) -> Vec<Peak> {
    let bin = |x: usize| x / (b.sep_x + 1);
    let mut bins: Vec<Vec<Peak>> = Vec::new();
    let mut peaks: Vec<Peak> = Vec::new();
    for c in cands {
        if peaks.len() >= limit {
            break;
        }
        let k = bin(c.x);
        let near = k.saturating_sub(1)..=k + 1;
        let hidden = near
            .filter_map(|j| bins.get(j))
            .any(|kept| kept.iter().any(|q| b.hides(q, &c)));
        if !hidden {
            if bins.len() <= k {
                bins.resize(k + 1, Vec::new());
            }
            bins[k].push(c);
            peaks.push(c);
        }
    }
    peaks
}

/// The candidates from [`streak_response`]'s whole map: for boxes too large for the
/// sweep's `i32` lanes, and the reference the sweep is tested against.
pub fn reference_candidates<'a>(
    img: impl Into<GrayView<'a>>,
    b: &StreakBoxes,
    threshold: impl FnOnce(&[u32]) -> i64,
) -> Vec<Peak> {
    let img: GrayView<'_> = img.into();
    let w = img.width;
    let resp = streak_response(img, b);
    let thr = threshold(&response_histogram(&resp, b.denominator()));
    resp.iter()
        .enumerate()
        .filter(|(_, &r)| r > thr)
        .map(|(i, &r)| Peak {
            response: r,
            x: i % w,
            y: i / w,
        })
        .collect()
}

/// How many streak peaks are refined for `max_markers` markers: four each, at most
/// [`MAX_PEAKS`].
pub fn peak_limit(max_markers: usize) -> usize {
    (4 * max_markers.max(1)).min(MAX_PEAKS)
}

/// Most streak peaks refined per frame (the shader refines one per invocation).
pub const MAX_PEAKS: usize = 256;
