//! ORB's image pyramid: OpenCV's bit-exact bilinear resize (`INTER_LINEAR_EXACT`,
//! `imgproc/src/resize.cpp`) from each level to the next (`../shared/ORB.md` §1).

use crate::image::GrayImage;

/// `(float)scaleFactor` of OpenCV's default ORB.
pub const SCALE_FACTOR: f32 = 1.2;
pub const N_LEVELS: usize = 8;

/// `s_L = (float)pow((double)scaleFactor, L)`.
pub fn level_scale(level: usize) -> f32 {
    (SCALE_FACTOR as f64).powi(level as i32) as f32
}

/// Level size: `cvRound(W / s_L)` × `cvRound(H / s_L)` in f32.
pub fn level_size(width: usize, height: usize, level: usize) -> (usize, usize) {
    let s = level_scale(level);
    let r = |n: usize| (n as f32 / s).round_ties_even() as usize;
    (r(width), r(height))
}

/// Per-destination-index source offset and 8-bit fixed-point weights `(w0, w1)`,
/// `w1 = round((f − floor f)·256)`, `w0 = 256 − w1`, with `f = (d + 0.5)·scale − 0.5`
/// and `scale = 1 / (dst/src)` in f64 as OpenCV computes it. Positions before the
/// first or past the last source pixel use that pixel alone.
pub fn coefficients(src: usize, dst: usize) -> Vec<(usize, u32, u32)> {
    let inv_scale = dst as f64 / src as f64;
    let scale = 1.0 / inv_scale;
    (0..dst)
        .map(|d| {
            let f = (d as f64 + 0.5) * scale - 0.5;
            let i = f.floor();
            let frac = f - i;
            let i = i as i64;
            if i < 0 {
                (0, 256, 0)
            } else if i >= src as i64 - 1 {
                (src - 1, 256, 0)
            } else {
                let w1 = (frac * 256.0).round_ties_even() as u32;
                (i as usize, 256 - w1, w1)
            }
        })
        .collect()
}

/// Bit-exact `resize(src, dst, (dw, dh), 0, 0, INTER_LINEAR_EXACT)` for 8-bit images.
pub fn resize_linear_exact(src: &GrayImage, dw: usize, dh: usize) -> GrayImage {
    let xc = coefficients(src.width, dw);
    let yc = coefficients(src.height, dh);
    let sw = src.width;
    // Both taps of every destination column, clamped to the row (the weight of a
    // clamped second tap is 0).
    let x0: Vec<usize> = xc.iter().map(|c| c.0).collect();
    let x1: Vec<usize> = xc.iter().map(|c| (c.0 + 1).min(sw - 1)).collect();
    let wx0: Vec<u16> = xc.iter().map(|c| c.1 as u16).collect();
    let wx1: Vec<u16> = xc.iter().map(|c| c.2 as u16).collect();
    // Horizontal pass into 8.8 fixed point (≤ 255·256, fits u16), one row per source row.
    let hpass = |y: usize, out: &mut [u16]| {
        let row = src.row(y);
        for (((o, (&a, &b)), &w0), &w1) in
            out.iter_mut().zip(x0.iter().zip(&x1)).zip(&wx0).zip(&wx1)
        {
            *o = row[a] as u16 * w0 + row[b] as u16 * w1;
        }
    };
    let mut out = GrayImage::new(dw, dh);
    let mut r0 = vec![0u16; dw];
    let mut r1 = vec![0u16; dw];
    let mut have: (usize, usize) = (usize::MAX, usize::MAX);
    for (dy, &(y, w0, w1)) in yc.iter().enumerate() {
        let y1 = (y + 1).min(src.height - 1);
        if have != (y, y1) {
            if have.1 == y {
                std::mem::swap(&mut r0, &mut r1);
            } else {
                hpass(y, &mut r0);
            }
            hpass(y1, &mut r1);
            have = (y, y1);
        }
        let dst = &mut out.data[dy * dw..(dy + 1) * dw];
        for ((d, &a), &b) in dst.iter_mut().zip(&r0).zip(&r1) {
            // 16 fractional bits rounded to nearest, as ufixedpoint32 → uint8.
            let v = a as u32 * w0 + b as u32 * w1;
            *d = ((v + (1 << 15)) >> 16) as u8;
        }
    }
    out
}

/// The eight unpadded levels, level 0 being the image itself.
pub fn build(img: &GrayImage) -> Vec<GrayImage> {
    let mut levels = Vec::with_capacity(N_LEVELS);
    levels.push(img.clone());
    for l in 1..N_LEVELS {
        let (w, h) = level_size(img.width, img.height, l);
        let next = resize_linear_exact(&levels[l - 1], w.max(1), h.max(1));
        levels.push(next);
    }
    levels
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn level_sizes_of_640x480() {
        let sizes: Vec<_> = (0..8).map(|l| level_size(640, 480, l)).collect();
        assert_eq!(
            sizes,
            vec![
                (640, 480),
                (533, 400),
                (444, 333),
                (370, 278),
                (309, 231),
                (257, 193),
                (214, 161),
                (179, 134)
            ]
        );
    }

    #[test]
    fn constant_image_stays_constant() {
        let img = GrayImage {
            width: 37,
            height: 23,
            data: vec![201; 37 * 23],
        };
        let r = resize_linear_exact(&img, 31, 19);
        assert!(r.data.iter().all(|&v| v == 201));
    }
}
