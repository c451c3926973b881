//! ORB exactly as OpenCV computes it (`../shared/ORB.md`; OpenCV
//! `features2d/src/orb.cpp`): pyramid, FAST-9 + non-max suppression, border filter,
//! `retainBest(2·quota)` by FAST score, Harris, `retainBest(quota)`, intensity-centroid
//! orientation, and rotated BRIEF on the 7×7 float-Gaussian-blurred level.
//!
//! Contract: for the default parameters the keypoint set (x, y, size, angle, response,
//! octave, as f32 bit patterns) and each keypoint's 32-byte descriptor equal OpenCV's,
//! compared as sets (OpenCV's order is not part of its contract). Tested against the
//! OpenCV 5.1 golden files for nfeatures 500 and 10.

use crate::detect::{fast, pyramid};
use crate::image::GrayImage;

pub const EDGE_THRESHOLD: usize = 31;
pub const PATCH_SIZE: usize = 31;
pub const HARRIS_BLOCK: usize = 7;
pub const HARRIS_K: f32 = 0.04;
pub const DEFAULT_NFEATURES: usize = 500;

/// Row half-widths of the radius-15 circular patch (OpenCV's `umax`).
const UMAX: [i32; 16] = [15, 15, 15, 15, 14, 14, 14, 13, 13, 12, 11, 10, 9, 8, 6, 3];

/// OpenCV's `bit_pattern_31_`: 256 point pairs `(x1, y1, x2, y2)`.
pub static PATTERN: [[i8; 4]; 256] = PATTERN_TABLE;
const PATTERN_TABLE: [[i8; 4]; 256] = include!("bit_pattern_31.in");

/// One ORB keypoint in level-0 coordinates, as OpenCV reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    pub x: f32,
    pub y: f32,
    pub size: f32,
    pub angle: f32,
    pub response: f32,
    pub octave: u32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct OrbResult {
    pub keypoints: Vec<Keypoint>,
    pub descriptors: Vec<[u8; 32]>,
}

/// Keypoints per level: OpenCV's float recurrence
/// `n0 = N(1 − f)/(1 − f^nlevels)`, level L gets `round(n0 f^L)`, the last the rest.
pub fn level_quotas(nfeatures: usize) -> [usize; pyramid::N_LEVELS] {
    let nlevels = pyramid::N_LEVELS;
    let factor = (1.0f64 / pyramid::SCALE_FACTOR as f64) as f32;
    let mut per_scale =
        nfeatures as f32 * (1.0 - factor) / (1.0 - (factor as f64).powi(nlevels as i32) as f32);
    let mut out = [0usize; pyramid::N_LEVELS];
    let mut sum = 0usize;
    for q in out.iter_mut().take(nlevels - 1) {
        *q = per_scale.round_ties_even().max(0.0) as usize;
        sum += *q;
        per_scale *= factor;
    }
    out[nlevels - 1] = nfeatures.saturating_sub(sum);
    out
}

/// A candidate on one level (integer level coordinates).
#[derive(Debug, Clone, Copy)]
pub(crate) struct LevelPoint {
    pub(crate) x: u32,
    pub(crate) y: u32,
    pub(crate) response: f32,
}

/// OpenCV's `KeyPointsFilter::retainBest`: keep every point whose response is at least
/// the n-th largest (ties at the boundary all survive); `n = 0` keeps none.
pub(crate) fn retain_best(points: &mut Vec<LevelPoint>, n: usize) {
    if points.len() <= n {
        return;
    }
    if n == 0 {
        points.clear();
        return;
    }
    let mut r: Vec<f32> = points.iter().map(|p| p.response).collect();
    r.select_nth_unstable_by(n - 1, |a, b| b.total_cmp(a));
    let boundary = r[n - 1];
    points.retain(|p| p.response >= boundary);
}

/// Harris response over the 7×7 block centred on `(x, y)`, integer sums then f32
/// exactly as OpenCV's `HarrisResponses` (no fused multiply-add).
pub fn harris_response(img: &GrayImage, x: usize, y: usize) -> f32 {
    let w = img.width;
    let d = &img.data;
    let r = HARRIS_BLOCK / 2;
    let (mut a, mut b, mut c) = (0i32, 0i32, 0i32);
    // The block's rows one at a time: the Sobel pair of its 7 pixels from the 9 columns
    // of the rows above, at and below it (integer sums, so order does not matter).
    const N: usize = HARRIS_BLOCK;
    for yy in y - r..=y + r {
        let line = |row: usize| -> [i32; N + 2] {
            let s = &d[row * w + x - r - 1..][..N + 2];
            std::array::from_fn(|k| s[k] as i32)
        };
        let (up, mid, down) = (line(yy - 1), line(yy), line(yy + 1));
        for k in 0..N {
            let ix = (mid[k + 2] - mid[k]) * 2 + (up[k + 2] - up[k]) + (down[k + 2] - down[k]);
            let iy = (down[k + 1] - up[k + 1]) * 2 + (down[k] - up[k]) + (down[k + 2] - up[k + 2]);
            a += ix * ix;
            b += iy * iy;
            c += ix * iy;
        }
    }
    let scale = 1.0f32 / ((4 * HARRIS_BLOCK) as f32 * 255.0);
    let s4 = scale * scale * scale * scale;
    let (fa, fb, fc) = (a as f32, b as f32, c as f32);
    let sum = fa + fb;
    (fa * fb - fc * fc - HARRIS_K * sum * sum) * s4
}

/// OpenCV's `fastAtan2` in degrees, `[0, 360)`, in plain f32.
pub fn fast_atan2(y: f32, x: f32) -> f32 {
    let k = (180.0f64 / std::f64::consts::PI) as f32;
    let p1 = 0.999_787_841_279_480_7f64 as f32 * k;
    let p3 = -0.325_808_397_464_097_5f64 as f32 * k;
    let p5 = 0.155_578_651_846_328_1f64 as f32 * k;
    let p7 = -0.044_326_555_547_921_28f64 as f32 * k;
    let (ax, ay) = (x.abs(), y.abs());
    let eps = f64::EPSILON as f32;
    let mut a = if ax >= ay {
        let c = ay / (ax + eps);
        let c2 = c * c;
        (((p7 * c2 + p5) * c2 + p3) * c2 + p1) * c
    } else {
        let c = ax / (ay + eps);
        let c2 = c * c;
        90.0 - (((p7 * c2 + p5) * c2 + p3) * c2 + p1) * c
    };
    if x < 0.0 {
        a = 180.0 - a;
    }
    if y < 0.0 {
        a = 360.0 - a;
    }
    a
}

/// Intensity-centroid orientation on the radius-15 circular patch (OpenCV `ICAngles`).
pub fn ic_angle(img: &GrayImage, x: usize, y: usize) -> f32 {
    let w = img.width as isize;
    let d = &img.data;
    let c = (y * img.width + x) as isize;
    let at = |o: isize| d[(c + o) as usize] as i32;
    let (mut m01, mut m10) = (0i32, 0i32);
    for u in -15..=15isize {
        m10 += u as i32 * at(u);
    }
    // Each row pair over all 31 columns, those outside the disc weighted 0: integer
    // sums, so the same moments as OpenCV's row-by-row walk, in vector lanes.
    for v in 1..=15isize {
        let dd = UMAX[v as usize];
        let (p0, m0) = ((c + v * w - 15) as usize, (c - v * w - 15) as usize);
        let (plus, minus) = (&d[p0..p0 + 31], &d[m0..m0 + 31]);
        let mut v_sum = 0i32;
        for k in 0..31 {
            let u = k as i32 - 15;
            let inside = (u.abs() <= dd) as i32;
            let (p, m) = (plus[k] as i32 * inside, minus[k] as i32 * inside);
            v_sum += p - m;
            m10 += u * (p + m);
        }
        m01 += v as i32 * v_sum;
    }
    fast_atan2(m01 as f32, m10 as f32)
}

/// OpenCV's σ = 2, 7-tap Gaussian (`getGaussianKernel(7, 2, CV_32F)`): computed in f64,
/// normalised, stored as f32.
pub fn blur_taps() -> [f32; 7] {
    let mut k = [0f64; 7];
    let mut sum = 0.0;
    for (i, v) in k.iter_mut().enumerate() {
        let x = i as f64 - 3.0;
        *v = (-(x * x) / (2.0 * 4.0)).exp();
        sum += *v;
    }
    k.map(|v| (v / sum) as f32)
}

/// The float-path 7×7 Gaussian blur at one pixel (row filter: Σ k_i·I in tap order;
/// column filter: symmetric, `k3·c + Σ k·(up + down)`), rounded to nearest even.
/// Valid where the 7×7 window is inside the image.
#[inline]
fn blurred_at(img: &GrayImage, taps: &[f32; 7], x: usize, y: usize) -> u8 {
    let w = img.width;
    let mut rows = [0f32; 7];
    for (j, r) in rows.iter_mut().enumerate() {
        let base = (y + j - 3) * w + x - 3;
        let px = &img.data[base..base + 7];
        let mut s = 0f32;
        for i in 0..7 {
            s += taps[i] * px[i] as f32;
        }
        *r = s;
    }
    let mut s = taps[3] * rows[3];
    for k in 1..=3 {
        s += taps[3 + k] * (rows[3 + k] + rows[3 - k]);
    }
    round_to_u8(s)
}

/// Adding it to an f32 of magnitude at most 2²² rounds it to the nearest integer, ties
/// to even (the sum lies in [2²³, 2²⁴), where the ulp is 1; the constant is even), and
/// leaves that integer plus 0x4B40_0000 in the sum's bits.
const MAGIC: f32 = 12_582_912.0;

/// `x.round_ties_even() as i32` for `|x| ≤ 2²²`, in lanes the compiler vectorises.
#[inline]
pub(crate) fn round_small(x: f32) -> i32 {
    (x + MAGIC).to_bits() as i32 - MAGIC.to_bits() as i32
}

/// `round_ties_even(s).clamp(0, 255) as u8`, in lanes the compiler vectorises (see
/// [`MAGIC`]). Clamping before rounding is the same as after, the bounds being
/// integers. `s` is never NaN (taps and pixels are finite).
#[inline]
fn round_to_u8(s: f32) -> u8 {
    ((s.clamp(0.0, 255.0) + MAGIC).to_bits() & 0xFF) as u8
}

/// The whole level blurred by `blurred_at`'s arithmetic (same operations in the same
/// order, so bit-identical), for levels with many keypoints. The 3-pixel border, which
/// no descriptor samples, is left 0.
pub fn blur_level(img: &GrayImage, taps: &[f32; 7]) -> GrayImage {
    let (w, h) = (img.width, img.height);
    let mut out = GrayImage::new(w, h);
    if w < 7 || h < 7 {
        return out;
    }
    // The row filter's results for the 7 rows under the column filter, rolling: source
    // row y lives in slot y % 7.
    let mut rows = vec![0f32; 7 * w];
    let row_filter = |y: usize, dst: &mut [f32]| {
        let src = img.row(y);
        for x in 3..w - 3 {
            let px = &src[x - 3..x + 4];
            let mut s = 0f32;
            for i in 0..7 {
                s += taps[i] * px[i] as f32;
            }
            dst[x] = s;
        }
    };
    for y in 0..6 {
        row_filter(y, &mut rows[y * w..(y + 1) * w]);
    }
    for y in 3..h - 3 {
        let next = y + 3;
        row_filter(next, &mut rows[(next % 7) * w..(next % 7 + 1) * w]);
        let r = |k: usize| {
            let slot = (y + k - 3) % 7;
            &rows[slot * w..(slot + 1) * w]
        };
        let (m3, m2, m1, c, p1, p2, p3) = (r(0), r(1), r(2), r(3), r(4), r(5), r(6));
        let dst = &mut out.data[y * w..(y + 1) * w];
        for x in 3..w - 3 {
            let mut s = taps[3] * c[x];
            s += taps[4] * (p1[x] + m1[x]);
            s += taps[5] * (p2[x] + m2[x]);
            s += taps[6] * (p3[x] + m3[x]);
            dst[x] = round_to_u8(s);
        }
    }
    out
}

/// Where a descriptor reads its blurred pixels.
enum Blurred<'a> {
    /// Blur each sampled pixel on demand (few keypoints on the level).
    OnDemand(&'a GrayImage, &'a [f32; 7]),
    /// Read a level blurred once by [`blur_level`].
    Level(&'a GrayImage),
}

/// `(cos θ, sin θ)` of a keypoint angle in degrees, as OpenCV: `θ = angle·(float)(π/180)`,
/// then the f64 cosine and sine rounded to f32.
pub fn angle_cos_sin(angle: f32) -> (f32, f32) {
    let theta = angle * (std::f64::consts::PI / 180.0) as f32;
    ((theta as f64).cos() as f32, (theta as f64).sin() as f32)
}

/// A keypoint's integer position on its own level: `round(pt · (1/s_L))` in f32.
pub fn level_position(kp: &Keypoint) -> (usize, usize) {
    let inv = 1.0f32 / pyramid::level_scale(kp.octave as usize);
    (
        (kp.x * inv).round_ties_even() as usize,
        (kp.y * inv).round_ties_even() as usize,
    )
}

/// The pattern's 512 sample points in pattern order (pair k's first point at 2k, its
/// second at 2k + 1), as f32 coordinates.
static PATTERN_POINTS: ([f32; 512], [f32; 512]) = {
    let table = PATTERN_TABLE;
    let (mut xs, mut ys) = ([0f32; 512], [0f32; 512]);
    let mut k = 0;
    while k < 256 {
        xs[2 * k] = table[k][0] as f32;
        ys[2 * k] = table[k][1] as f32;
        xs[2 * k + 1] = table[k][2] as f32;
        ys[2 * k + 1] = table[k][3] as f32;
        k += 1;
    }
    (xs, ys)
};

/// Rotated BRIEF: each pattern point `(px, py)` is read at
/// `(cx + round(px·a − py·b), cy + round(px·b + py·a))`, `(a, b) = (cos θ, sin θ)`,
/// and bit j of byte i is `first < second` of pair `8i + j`. The 512 rotations are
/// computed in f32 lanes (the same operations in the same order as one at a time).
fn describe(src: &Blurred<'_>, cx: usize, cy: usize, angle: f32) -> [u8; 32] {
    let (a, b) = angle_cos_sin(angle);
    let (xs, ys) = &PATTERN_POINTS;
    let mut ix = [0i32; 512];
    let mut iy = [0i32; 512];
    for k in 0..512 {
        ix[k] = round_small(xs[k] * a - ys[k] * b);
        iy[k] = round_small(xs[k] * b + ys[k] * a);
    }
    let mut v = [0u8; 512];
    match src {
        Blurred::Level(img) => {
            let w = img.width as isize;
            let centre = (cy * img.width + cx) as isize;
            for k in 0..512 {
                v[k] = img.data[(centre + iy[k] as isize * w + ix[k] as isize) as usize];
            }
        }
        Blurred::OnDemand(img, taps) => {
            for k in 0..512 {
                let x = (cx as isize + ix[k] as isize) as usize;
                let y = (cy as isize + iy[k] as isize) as usize;
                v[k] = blurred_at(img, taps, x, y);
            }
        }
    }
    let mut desc = [0u8; 32];
    for (byte, pairs) in desc.iter_mut().zip(v.chunks_exact(16)) {
        let mut val = 0u8;
        for j in 0..8 {
            val |= ((pairs[2 * j] < pairs[2 * j + 1]) as u8) << j;
        }
        *byte = val;
    }
    desc
}

/// Whether a level takes part: it has a quota and room inside the 31-px border.
pub(crate) fn level_used(quota: usize, w: usize, h: usize) -> bool {
    quota > 0 && w > 2 * EDGE_THRESHOLD && h > 2 * EDGE_THRESHOLD
}

/// FAST's scan rectangle on a level: 30 px in, so that the suppression of the points ORB
/// keeps (31 px in) sees its neighbours' scores.
pub(crate) fn fast_rect(w: usize, h: usize) -> (usize, usize, usize, usize) {
    let e = EDGE_THRESHOLD - 1;
    (e, e, w - e, h - e)
}

/// FAST corners inside the border (OpenCV's `runByImageBorder`), ranked by FAST score.
pub(crate) fn candidates(corners: Vec<fast::Corner>, w: usize, h: usize) -> Vec<LevelPoint> {
    corners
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
        .collect()
}

/// FAST's scan order (row, then column): the order ORB's level points keep.
pub(crate) fn candidates_order(a: &LevelPoint, b: &LevelPoint) -> std::cmp::Ordering {
    (a.y, a.x).cmp(&(b.y, b.x))
}

/// The reported keypoint of a level point: position and size scaled to level 0.
pub(crate) fn level_keypoint(p: &LevelPoint, angle: f32, level: usize) -> Keypoint {
    let s = pyramid::level_scale(level);
    Keypoint {
        x: p.x as f32 * s,
        y: p.y as f32 * s,
        size: PATCH_SIZE as f32 * s,
        angle,
        response: p.response,
        octave: level as u32,
    }
}

/// ORB keypoints and descriptors of an 8-bit image with OpenCV's defaults and the
/// given `nfeatures`.
pub fn detect_and_compute(img: &GrayImage, nfeatures: usize) -> OrbResult {
    let levels = pyramid::build(img);
    let quotas = level_quotas(nfeatures);
    let taps = blur_taps();
    let mut keypoints = Vec::new();
    let mut descriptors = Vec::new();
    for (l, level) in levels.iter().enumerate() {
        let quota = quotas[l];
        let (w, h) = (level.width, level.height);
        if !level_used(quota, w, h) {
            continue;
        }
        let mut pts = candidates(
            fast::detect_in(level, fast::FAST_THRESHOLD, true, fast_rect(w, h)),
            w,
            h,
        );
        retain_best(&mut pts, 2 * quota);
        for p in &mut pts {
            p.response = harris_response(level, p.x as usize, p.y as usize);
        }
        retain_best(&mut pts, quota);
        // Measured: blurring the whole level (vectorised) costs about 2 cycles a pixel;
        // blurring one sample on demand (49 dependent multiply-adds) about 200, and a
        // descriptor takes 512 samples.
        let whole = pts.len() * 512 * 200 > w * h * 2;
        let blurred_level = whole.then(|| blur_level(level, &taps));
        let src = match &blurred_level {
            Some(b) => Blurred::Level(b),
            None => Blurred::OnDemand(level, &taps),
        };
        for p in pts {
            let angle = ic_angle(level, p.x as usize, p.y as usize);
            let kp = level_keypoint(&p, angle, l);
            // OpenCV samples at cvRound(pt · (1/s)), i.e. back in level coordinates.
            let (cx, cy) = level_position(&kp);
            descriptors.push(describe(&src, cx, cy, angle));
            keypoints.push(kp);
        }
    }
    OrbResult {
        keypoints,
        descriptors,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn level_blur_equals_pointwise_blur() {
        let mut rng = crate::rng::SplitMix64::new(9);
        let img = GrayImage {
            width: 41,
            height: 23,
            data: (0..41 * 23).map(|_| (rng.next_u64() >> 56) as u8).collect(),
        };
        let taps = blur_taps();
        let whole = blur_level(&img, &taps);
        for y in 3..20 {
            for x in 3..38 {
                assert_eq!(whole.get(x, y), blurred_at(&img, &taps, x, y), "({x}, {y})");
            }
        }
    }

    #[test]
    fn magic_rounding_is_plain_rounding() {
        let mut rng = crate::rng::SplitMix64::new(3);
        let mut xs: Vec<f32> = (0..20_000)
            .map(|_| (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32 * 600.0 - 300.0)
            .collect();
        // Ties (both parities), integers, the bounds and just past them.
        xs.extend((-300..300).flat_map(|k| [k as f32, k as f32 + 0.5, k as f32 - 0.5]));
        xs.extend([
            0.0,
            -0.0,
            255.0,
            255.49998,
            255.5,
            256.0,
            -0.49999997,
            1e-30,
            -1e-30,
        ]);
        for &x in &xs {
            assert_eq!(round_small(x), x.round_ties_even() as i32, "{x}");
            assert_eq!(
                round_to_u8(x),
                x.round_ties_even().clamp(0.0, 255.0) as u8,
                "{x}"
            );
        }
    }

    #[test]
    fn quotas_match_opencv() {
        assert_eq!(level_quotas(500), [109, 90, 75, 63, 52, 44, 36, 31]);
        assert_eq!(level_quotas(10), [2, 2, 2, 1, 1, 1, 1, 0]);
    }

    #[test]
    fn blur_taps_match_spec() {
        let t = blur_taps();
        let spec = [0.0701593, 0.1310749, 0.1907128, 0.2161059];
        for i in 0..4 {
            assert!(
                (t[i] - spec[i]).abs() < 5e-8 && t[i] == t[6 - i],
                "{i}: {}",
                t[i]
            );
        }
    }

    #[test]
    fn fast_atan2_quadrants() {
        assert!((fast_atan2(0.0, 1.0) - 0.0).abs() < 1e-3);
        assert!((fast_atan2(1.0, 0.0) - 90.0).abs() < 1e-2);
        assert!((fast_atan2(0.0, -1.0) - 180.0).abs() < 1e-3);
        assert!((fast_atan2(-1.0, 0.0) - 270.0).abs() < 1e-2);
        assert!((fast_atan2(1.0, 1.0) - 45.0).abs() < 1e-2);
    }
}
