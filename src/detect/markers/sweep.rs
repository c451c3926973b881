//! Steps 1 and 2 of the detector ([`super`]) in one sweep down the image, at close to
//! the speed the pixels are read: the same integers as [`super::streak_response`] and
//! the same candidates as thresholding its map, computed in `i32` lanes the compiler
//! vectorises, in buffers each thread keeps from frame to frame (no full-size map of
//! `i64`). Uses the detector's boxes and the image only.
//!
//! Row by row, the column sums over the boxes' height are updated in place (one row
//! added, one taken away); the box sums along the row are built by doubling (sums of 1,
//! 2, 4, … columns, each step one pass of adds), so a box of `k` columns costs
//! `O(log k)` passes; the centre boxes' sums are kept for the last `lift + 1` rows, so
//! the box above is a lookup. The response row is written to a map of `i32` and the
//! histogram's samples taken from it as it is made; once the threshold is known, only
//! the rows and 16-column blocks whose maximum passes it are read again.

use std::cell::RefCell;

use super::streak::{response_bin, Peak, StreakBoxes, RESPONSE_BINS, SAMPLE_STRIDE};
use crate::image::GrayView;

/// Columns per block of the second look (its maximum is kept).
const BLOCK: usize = 16;

/// Whether the sweep's `i32` lanes hold every sum and product of these boxes on a frame
/// `w` pixels wide: a response's two terms are each at most `255 · centre_n · flank_n`.
pub(super) fn fits_i32(b: &StreakBoxes, w: usize) -> bool {
    // 257: the bins' correction multiplies a quotient of up to 256 by the denominator.
    let bound = 257i128 * b.centre_n() as i128 * b.flank_n() as i128;
    let col = 255i128 * b.tall as i128 * w as i128;
    bound <= i32::MAX as i128 && col <= i32::MAX as i128
}

/// Buffers reused from frame to frame on each thread.
#[derive(Default)]
struct Scratch {
    col: Vec<i32>,
    /// Centre-box sums of the last `lift + 1` rows, `w + 1 − width` each (the box
    /// starting at the index).
    centre: Vec<i32>,
    flank: Vec<i32>,
    /// The doubling's buffers.
    pow: Vec<i32>,
    next: Vec<i32>,
    /// The response of rows `lift..rows`, columns `reach..w − reach`.
    map: Vec<i32>,
    row_max: Vec<i32>,
    samples: Vec<i32>,
    bins: Vec<usize>,
    block_max: Vec<i32>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// `out[x] = v[x] + … + v[x + k − 1]` for every `x` of `out` (`out.len() = v.len() + 1
/// − k`, `k ≥ 1`), by doubling: sums of `2^j` columns, each made from the last in one
/// pass (in `a` and `b` in turn), added into `out` at the offsets of `k`'s set bits.
fn box_sums(v: &[i32], k: usize, a: &mut Vec<i32>, b: &mut Vec<i32>, out: &mut [i32]) {
    let n = out.len();
    let mut filled = false;
    let mut take = |part: &[i32], out: &mut [i32]| {
        if filled {
            for (o, p) in out.iter_mut().zip(part) {
                *o += *p;
            }
        } else {
            out.copy_from_slice(part);
            filled = true;
        }
    };
    let mut offset = 0;
    if k & 1 == 1 {
        take(&v[..n], out);
        offset = 1;
    }
    let mut bits = k >> 1;
    if bits == 0 {
        return;
    }
    a.clear();
    a.extend(v.iter().zip(&v[1..]).map(|(p, q)| p + q));
    let (mut cur, mut spare) = (a, b);
    let mut width = 2;
    loop {
        if bits & 1 == 1 {
            take(&cur[offset..offset + n], out);
            offset += width;
        }
        bits >>= 1;
        if bits == 0 {
            return;
        }
        spare.clear();
        spare.extend(cur.iter().zip(&cur[width..]).map(|(p, q)| p + q));
        std::mem::swap(&mut cur, &mut spare);
        width *= 2;
    }
}

/// How many of the row-major indices `lo..hi` are multiples of [`SAMPLE_STRIDE`].
fn sampled_in(lo: usize, hi: usize) -> u32 {
    let s = SAMPLE_STRIDE;
    (hi.div_ceil(s) - lo.div_ceil(s)) as u32
}

/// `floor(num / den)` from an `f32` multiplication by the reciprocal (within one of the
/// quotient while it is under 2^16), corrected to exact in integers; branch-free, so a
/// row's samples go through in vector lanes. [`fits_i32`] keeps `257 · den` in `i32`.
fn floor_div(num: i32, den: i32, inv: f32) -> i32 {
    let q = (num as f32 * inv).floor() as i32;
    let q = q - (q * den > num) as i32;
    q + ((q + 1) * den <= num) as i32
}

/// A response row's histogram samples (every [`SAMPLE_STRIDE`]-th from `first`) binned
/// into `parts`, four histograms in turn: a run of samples in one bin is not one chain of
/// increments through memory.
fn sample_row(
    samples: &mut Vec<i32>,
    bins: &mut Vec<usize>,
    row: &[i32],
    first: usize,
    b: &StreakBoxes,
    parts: &mut [[u32; RESPONSE_BINS]; 4],
) {
    let den = b.denominator() as i32;
    let inv = 1.0 / den as f32;
    samples.clear();
    samples.extend(row.iter().skip(first).step_by(SAMPLE_STRIDE).copied());
    bins.clear();
    bins.extend(
        samples
            .iter()
            .map(|&v| (floor_div(v, den, inv) + 256).clamp(0, RESPONSE_BINS as i32 - 1) as usize),
    );
    for (i, &bin) in bins.iter().enumerate() {
        parts[i % 4][bin] += 1;
    }
}

/// The candidates of [`super::streak_peaks`] before suppression: every box top whose
/// response numerator exceeds `threshold(histogram)`, in row-major order; exactly those
/// of [`super::streak_response`]'s map. The caller checks [`fits_i32`] first.
pub(super) fn candidates(
    img: GrayView<'_>,
    b: &StreakBoxes,
    threshold: impl FnOnce(&[u32]) -> i64,
) -> Vec<Peak> {
    SCRATCH.with(|s| sweep(&mut s.borrow_mut(), img, b, threshold))
}

fn sweep(
    s: &mut Scratch,
    img: GrayView<'_>,
    b: &StreakBoxes,
    threshold: impl FnOnce(&[u32]) -> i64,
) -> Vec<Peak> {
    let (w, h) = (img.width, img.height);
    // Boxes that do not fit respond zero everywhere, and zero never passes a threshold
    // of at least `min_contrast` above the median.
    if !b.fits(w, h) {
        return Vec::new();
    }
    let mut hist = vec![0u32; RESPONSE_BINS];
    let zero_bin = response_bin(0, b.denominator());
    let (tall, lift, half, gap, reach) = (b.tall, b.lift, b.half, b.gap, b.reach());
    let (cw, fw) = (2 * half + 1, b.flank);
    let (cn, fnn) = (b.centre_n() as i32, b.flank_n() as i32);
    let rows = h - tall;
    let n = w - 2 * reach;
    let ring = lift + 1;
    let data = img.data;

    s.col.clear();
    s.col.resize(w, 0);
    for y in 0..tall {
        for (c, &p) in s.col.iter_mut().zip(&data[y * w..(y + 1) * w]) {
            *c += p as i32;
        }
    }
    let cs_len = w + 1 - cw;
    s.centre.clear();
    s.centre.resize(ring * cs_len, 0);
    // Every entry of the map is written before it is read.
    s.map.resize((rows - lift) * n, 0);
    s.row_max.clear();
    s.row_max.resize(rows - lift, i32::MIN);
    let blocks = n.div_ceil(BLOCK);
    s.block_max.clear();
    s.block_max.resize((rows - lift) * blocks, i32::MIN);

    // The rows above the first box top, and those below the last, respond zero.
    hist[zero_bin] += sampled_in(0, lift * w) + sampled_in(rows * w, h * w);
    let mut parts = [[0u32; RESPONSE_BINS]; 4];
    for y in 0..rows {
        if y > 0 {
            let add = &data[(y + tall - 1) * w..][..w];
            let sub = &data[(y - 1) * w..][..w];
            for ((c, &a), &d) in s.col.iter_mut().zip(add).zip(sub) {
                *c += a as i32 - d as i32;
            }
        }
        let slot = (y % ring) * cs_len;
        box_sums(
            &s.col,
            cw,
            &mut s.pow,
            &mut s.next,
            &mut s.centre[slot..slot + cs_len],
        );
        if y < lift {
            continue;
        }
        let flank: &[i32] = if fw == cw {
            &s.centre[slot..slot + cs_len]
        } else {
            s.flank.resize(w + 1 - fw, 0);
            box_sums(&s.col, fw, &mut s.pow, &mut s.next, &mut s.flank);
            &s.flank
        };
        let over = ((y - lift) % ring) * cs_len;
        // Box starting indices for the box top at column x = reach + i.
        let here = &s.centre[slot + reach - half..][..n];
        let above = &s.centre[over + reach - half..][..n];
        let left = &flank[..n];
        let right = &flank[reach + gap + 1..][..n];
        let r = y - lift;
        let out = &mut s.map[r * n..(r + 1) * n];
        for ((((o, &c), &a), &l), &rt) in out.iter_mut().zip(here).zip(above).zip(left).zip(right) {
            *o = c * fnn - (l.max(rt) * cn).max(a * fnn);
        }
        let bm = &mut s.block_max[r * blocks..(r + 1) * blocks];
        for (m, chunk) in bm.iter_mut().zip(out.chunks(BLOCK)) {
            *m = chunk.iter().copied().fold(i32::MIN, i32::max);
        }
        s.row_max[r] = bm.iter().copied().fold(i32::MIN, i32::max);
        // The histogram's samples of this row: the border columns respond zero.
        let base = y * w;
        hist[zero_bin] += sampled_in(base, base + reach) + sampled_in(base + w - reach, base + w);
        let first = (base + reach).div_ceil(SAMPLE_STRIDE) * SAMPLE_STRIDE - base - reach;
        let row = &s.map[r * n..(r + 1) * n];
        sample_row(&mut s.samples, &mut s.bins, row, first, b, &mut parts);
    }

    for part in &parts {
        for (h, &c) in hist.iter_mut().zip(part.iter()) {
            *h += c;
        }
    }
    let t = threshold(&hist);
    above(s, rows - lift, n, t, |r, i| (reach + i, r + lift))
}

/// The map's entries over `t` (rows of `n`), strongest or not, in row-major order: only
/// the rows and blocks whose maximum passes are read. `at(row, column)` gives a map
/// entry's box top.
fn above(
    s: &Scratch,
    rows: usize,
    n: usize,
    t: i64,
    at: impl Fn(usize, usize) -> (usize, usize),
) -> Vec<Peak> {
    let blocks = n.div_ceil(BLOCK);
    let mut out = Vec::new();
    for r in 0..rows {
        if (s.row_max[r] as i64) <= t {
            continue;
        }
        let row = &s.map[r * n..(r + 1) * n];
        for (k, &m) in s.block_max[r * blocks..(r + 1) * blocks].iter().enumerate() {
            if (m as i64) <= t {
                continue;
            }
            let x0 = k * BLOCK;
            for (i, &v) in row[x0..(x0 + BLOCK).min(n)].iter().enumerate() {
                if v as i64 > t {
                    let (x, y) = at(r, x0 + i);
                    out.push(Peak {
                        response: v as i64,
                        x,
                        y,
                    });
                }
            }
        }
    }
    out
}
