//! Steps 1 and 2 of the detector ([`super`]) in one sweep down the image: the same
//! integers as [`super::streak_response`] and the same candidates as thresholding its
//! map, computed in lanes the compiler vectorises, in buffers each thread keeps from
//! frame to frame (no full-size map of `i64`). Uses the detector's boxes and the image
//! only.
//!
//! Row by row, the column sums over the boxes' height are updated in place (one row
//! added, one taken away). The box sums along the row are summed in registers for boxes
//! up to [`DIRECT`] columns; wider ones are built by doubling (sums of 1, 2, 4, …
//! columns, each step one pass of adds, `O(log k)` passes for `k` columns). The centre
//! boxes' sums are kept for the last `lift + 1` rows, so the box above is a lookup.
//! Column and box sums are `u16` where every box sum fits one (twice the lanes of
//! `i32`), the response `i32`. Every pass runs over a whole number of [`CHUNK`]s, past
//! the row's end into zeroed padding, so no pass ends in a scalar remainder; what lies
//! past the valid columns is never read as a result. The response row is written to a
//! map of `i32` and the histogram's samples taken from it as it is made; once the
//! threshold is known, only the rows, and in them the chunks, whose maximum passes it
//! are read again.

use std::cell::RefCell;

use super::streak::{response_bin, Peak, StreakBoxes, RESPONSE_BINS, SAMPLE_STRIDE};
use crate::detect::orb::round_small;
use crate::image::GrayView;

/// Elements every pass runs over a whole number of (a multiple of the widest vector
/// loop's step).
const CHUNK: usize = 64;

/// Histograms a row's samples are counted into in turn (their sum is the histogram): a
/// run of samples in one bin is not one chain of increments through memory.
const PARTS: usize = 8;

/// Boxes up to this many columns are summed in registers, [`CHUNK`] columns at a time
/// (`k` loads and adds, one store); wider ones by doubling (`O(log k)` passes through
/// memory, where the direct sum's cost grows with `k`).
const DIRECT: usize = 16;

fn padded(n: usize) -> usize {
    n.div_ceil(CHUNK) * CHUNK
}

/// Whether the sweep's `i32` lanes hold every sum and product of these boxes on a frame
/// `w` pixels wide: a response's two terms are each at most `255 · centre_n · flank_n`.
pub(super) fn fits_i32(b: &StreakBoxes, w: usize) -> bool {
    // 257: the bins' correction multiplies a quotient of up to 256 by the denominator.
    let bound = 257i128 * b.centre_n() as i128 * b.flank_n() as i128;
    let col = 255i128 * b.tall as i128 * w as i128;
    bound <= i32::MAX as i128 && col <= i32::MAX as i128
}

/// Whether every column and box sum of these boxes fits a `u16`.
fn fits_u16(b: &StreakBoxes) -> bool {
    255 * b.tall * (2 * b.half + 1).max(b.flank) <= u16::MAX as usize
}

/// The integer type of the column and box sums.
trait Lane: Copy + Default + Ord {
    fn of(p: u8) -> Self;
    /// Sums and differences, exact because the true value is in range.
    fn plus(self, o: Self) -> Self;
    fn minus(self, o: Self) -> Self;
    fn wide(self) -> i32;
}

/// Both lanes: exact wrapping arithmetic, widened to the response's `i32`.
macro_rules! lane {
    ($t:ty) => {
        impl Lane for $t {
            fn of(p: u8) -> Self {
                p as $t
            }
            fn plus(self, o: Self) -> Self {
                self.wrapping_add(o)
            }
            fn minus(self, o: Self) -> Self {
                self.wrapping_sub(o)
            }
            fn wide(self) -> i32 {
                self as i32
            }
        }
    };
}
lane!(u16);
lane!(i32);

/// The column and box sums' buffers, all [`Layout::len`] long.
#[derive(Default)]
struct Sums<L> {
    col: Vec<L>,
    /// Centre-box sums of the last `lift + 1` rows, [`Layout::out`] each (the box
    /// starting at the index).
    centre: Vec<L>,
    flank: Vec<L>,
    /// The doubling's buffers.
    pow: Vec<L>,
    next: Vec<L>,
}

/// The response map and what is kept of it.
#[derive(Default)]
struct Maps {
    /// The response of rows `lift..rows` (box tops), columns `reach..w − reach`, rows
    /// `stride` apart; past the valid columns `i32::MIN`.
    map: Vec<i32>,
    stride: usize,
    /// At least each row's maximum.
    row_max: Vec<i32>,
    samples: Vec<i32>,
    bins: Vec<u16>,
}

/// Buffers reused from frame to frame on each thread.
#[derive(Default)]
struct Scratch {
    narrow: Sums<u16>,
    wide: Sums<i32>,
    maps: Maps,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// The padded lengths of one frame's buffers.
#[derive(Clone, Copy)]
struct Layout {
    /// Box sums computed per row (every valid box start, and past them into padding).
    out: usize,
    /// Every buffer's length: what the doubling reads past `out`.
    len: usize,
    /// Sums of `2^j` columns are computed over this many entries.
    pass: usize,
}

impl Layout {
    fn of(w: usize, widest: usize) -> Self {
        // The response row reads box starts up to `w + CHUNK` (see `responses`).
        let out = padded(w) + CHUNK;
        let pass = out + padded(widest);
        // A doubling pass over `pass` entries reads its source up to `width ≤ widest / 2`
        // past them; a box's last take reads up to `widest − 1` past `out`, inside `pass`.
        Layout {
            out,
            pass,
            len: pass + padded(widest / 2 + 1),
        }
    }
}

/// `out[x] = v[x] + … + v[x + k − 1]` for `x < out.len()` (`v`, `a`, `b` of the
/// layout's length, `k ≥ 1`): up to [`DIRECT`] columns directly, else by doubling, sums
/// of `2^j` columns each made from the last in one pass over [`Layout::pass`] entries
/// (in `a` and `b` in turn) and added into `out` at the offsets of `k`'s set bits.
/// Entries whose sums would reach past `v`'s valid columns hold sums of its padding.
fn box_sums<L: Lane>(v: &[L], k: usize, lay: Layout, a: &mut [L], b: &mut [L], out: &mut [L]) {
    let n = out.len();
    if k <= DIRECT {
        for (i, o) in out.chunks_exact_mut(CHUNK).enumerate() {
            let x = i * CHUNK;
            let mut acc = [L::default(); CHUNK];
            for j in 0..k {
                for (s, &p) in acc.iter_mut().zip(&v[x + j..x + j + CHUNK]) {
                    *s = s.plus(p);
                }
            }
            o.copy_from_slice(&acc);
        }
        return;
    }
    let mut filled = false;
    let mut take = |part: &[L], out: &mut [L]| {
        if filled {
            for (o, p) in out.iter_mut().zip(part) {
                *o = o.plus(*p);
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
    let m = lay.pass;
    for ((d, p), q) in a[..m].iter_mut().zip(&v[..m]).zip(&v[1..m + 1]) {
        *d = p.plus(*q);
    }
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
        for ((d, p), q) in spare[..m]
            .iter_mut()
            .zip(&cur[..m])
            .zip(&cur[width..width + m])
        {
            *d = p.plus(*q);
        }
        std::mem::swap(&mut cur, &mut spare);
        width *= 2;
    }
}

/// How many of the row-major indices `lo..hi` are multiples of [`SAMPLE_STRIDE`].
fn sampled_in(lo: usize, hi: usize) -> u32 {
    let s = SAMPLE_STRIDE;
    (hi.div_ceil(s) - lo.div_ceil(s)) as u32
}

/// `floor(num / den)` from an `f32` multiplication by the reciprocal rounded to an
/// integer (within one of the quotient while it is under 2^16), corrected to exact in
/// integers; branch-free and without a saturating cast, so a row's samples go through
/// in vector lanes. [`fits_i32`] keeps `257 · den` in `i32`.
fn floor_div(num: i32, den: i32, inv: f32) -> i32 {
    let q = round_small(num as f32 * inv);
    let q = q - (q * den > num) as i32;
    q + ((q + 1) * den <= num) as i32
}

/// A response row's histogram samples (every [`SAMPLE_STRIDE`]-th from `first`) binned
/// into `parts`, [`PARTS`] histograms in turn.
fn sample_row(
    samples: &mut Vec<i32>,
    bins: &mut Vec<u16>,
    row: &[i32],
    first: usize,
    den: i32,
    parts: &mut [[u32; RESPONSE_BINS]; PARTS],
) {
    let inv = 1.0 / den as f32;
    let taken = row.get(first..).unwrap_or(&[]);
    let whole = taken.chunks_exact(SAMPLE_STRIDE);
    let rest = whole.remainder().first().copied();
    samples.clear();
    samples.extend(whole.map(|c| c[0]));
    samples.extend(rest);
    bins.clear();
    bins.extend(
        samples
            .iter()
            .map(|&v| (floor_div(v, den, inv) + 256).clamp(0, RESPONSE_BINS as i32 - 1) as u16),
    );
    // The mask is a no-op on clamped bins (RESPONSE_BINS is a power of two) that spares
    // the bounds check.
    for run in bins.chunks(PARTS) {
        for (part, &bin) in parts.iter_mut().zip(run) {
            part[bin as usize & (RESPONSE_BINS - 1)] += 1;
        }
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
    // Boxes that do not fit respond zero everywhere, and zero never passes a threshold
    // of at least `min_contrast` above the median.
    if !b.fits(img.width, img.height) {
        return Vec::new();
    }
    SCRATCH.with(|s| {
        let Scratch { narrow, wide, maps } = &mut *s.borrow_mut();
        let hist = if fits_u16(b) {
            responses(narrow, maps, img, b)
        } else {
            responses(wide, maps, img, b)
        };
        let t = threshold(&hist);
        let (reach, lift) = (b.reach(), b.lift);
        above(maps, t, |r, i| (reach + i, r + lift))
    })
}

/// The response map of every box top with its row maxima, and the histogram of its
/// samples.
fn responses<L: Lane>(
    s: &mut Sums<L>,
    m: &mut Maps,
    img: GrayView<'_>,
    b: &StreakBoxes,
) -> Vec<u32> {
    let (w, h) = (img.width, img.height);
    let mut hist = vec![0u32; RESPONSE_BINS];
    let den = b.denominator();
    let zero_bin = response_bin(0, den);
    let (tall, lift, half, gap, reach) = (b.tall, b.lift, b.half, b.gap, b.reach());
    let (cw, fw) = (2 * half + 1, b.flank);
    let (cn, fnn) = (b.centre_n() as i32, b.flank_n() as i32);
    let rows = h - tall;
    let n = w - 2 * reach;
    let ring = lift + 1;
    let data = img.data;
    let lay = Layout::of(w, cw.max(fw));

    // Zeroed past the row: what the padded passes read there.
    for v in [&mut s.col, &mut s.flank, &mut s.pow, &mut s.next] {
        v.clear();
        v.resize(lay.len, L::default());
    }
    for y in 0..tall {
        for (c, &p) in s.col.iter_mut().zip(&data[y * w..(y + 1) * w]) {
            *c = c.plus(L::of(p));
        }
    }
    s.centre.clear();
    s.centre.resize(ring * lay.out, L::default());
    let stride = padded(n);
    m.stride = stride;
    // Every entry of the map is written before it is read.
    m.map.resize((rows - lift) * stride, 0);
    m.row_max.clear();
    m.row_max.resize(rows - lift, i32::MIN);

    // The rows above the first box top, and those below the last, respond zero.
    hist[zero_bin] += sampled_in(0, lift * w) + sampled_in(rows * w, h * w);
    let mut parts = [[0u32; RESPONSE_BINS]; PARTS];
    for y in 0..rows {
        if y > 0 {
            let add = &data[(y + tall - 1) * w..][..w];
            let sub = &data[(y - 1) * w..][..w];
            for ((c, &a), &d) in s.col.iter_mut().zip(add).zip(sub) {
                *c = c.plus(L::of(a)).minus(L::of(d));
            }
        }
        let slot = (y % ring) * lay.out;
        let centre = &mut s.centre[slot..slot + lay.out];
        box_sums(&s.col, cw, lay, &mut s.pow, &mut s.next, centre);
        if y < lift {
            continue;
        }
        let flank: &[L] = if fw == cw {
            &s.centre[slot..slot + lay.out]
        } else {
            let out = &mut s.flank[..lay.out];
            box_sums(&s.col, fw, lay, &mut s.pow, &mut s.next, out);
            &s.flank
        };
        let over = ((y - lift) % ring) * lay.out;
        // Box starting indices for the box top at column x = reach + i, for i up to
        // `stride ≤ n + CHUNK`: the right flank's start reaches `w + CHUNK`, inside
        // `lay.out`.
        let here = &s.centre[slot + reach - half..][..stride];
        let above = &s.centre[over + reach - half..][..stride];
        let left = &flank[..stride];
        let right = &flank[reach + gap + 1..][..stride];
        let r = y - lift;
        let out = &mut m.map[r * stride..(r + 1) * stride];
        // The maximum is taken over the padding too: at least the row's, which is all
        // a filter needs.
        let mut most = i32::MIN;
        for ((((o, &c), &a), &l), &rt) in out.iter_mut().zip(here).zip(above).zip(left).zip(right) {
            *o = c.wide() * fnn - (l.max(rt).wide() * cn).max(a.wide() * fnn);
            most = most.max(*o);
        }
        out[n..].fill(i32::MIN);
        m.row_max[r] = most;
        // The histogram's samples of this row: the border columns respond zero.
        let base = y * w;
        hist[zero_bin] += sampled_in(base, base + reach) + sampled_in(base + w - reach, base + w);
        let first = (base + reach).div_ceil(SAMPLE_STRIDE) * SAMPLE_STRIDE - base - reach;
        let valid = &out[..n];
        sample_row(
            &mut m.samples,
            &mut m.bins,
            valid,
            first,
            den as i32,
            &mut parts,
        );
    }

    for part in &parts {
        for (h, &c) in hist.iter_mut().zip(part.iter()) {
            *h += c;
        }
    }
    hist
}

/// The map's entries over `t`, in row-major order: only the rows whose maximum passes
/// are read, and of them the [`CHUNK`]s whose maximum passes, into a bit mask.
/// `at(row, column)` gives a map entry's box top.
fn above(m: &Maps, t: i64, at: impl Fn(usize, usize) -> (usize, usize)) -> Vec<Peak> {
    let mut out = Vec::new();
    // Every entry, the padding's `i32::MIN` included, is at most `i32::MAX`; and is
    // above `i32::MIN` only where valid.
    let Ok(t) = i32::try_from(t.max(i32::MIN as i64)) else {
        return out;
    };
    for (r, &mx) in m.row_max.iter().enumerate() {
        if mx <= t {
            continue;
        }
        let row = &m.map[r * m.stride..(r + 1) * m.stride];
        for (k, chunk) in row.chunks_exact(CHUNK).enumerate() {
            if chunk.iter().copied().fold(i32::MIN, i32::max) <= t {
                continue;
            }
            let mut mask = 0u64;
            for (j, &v) in chunk.iter().enumerate() {
                mask |= ((v > t) as u64) << j;
            }
            while mask != 0 {
                let i = k * CHUNK + mask.trailing_zeros() as usize;
                mask &= mask - 1;
                let (x, y) = at(r, i);
                out.push(Peak {
                    response: row[i] as i64,
                    x,
                    y,
                });
            }
        }
    }
    out
}
