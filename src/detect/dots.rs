//! Bright dots in an ultrasound frame (wire cross-sections of an N-wire phantom, steel
//! balls): a grey-level opening with a disc removes speckle thinner than a dot, a
//! threshold a given fraction of the way from the opened frame's darkest to its
//! brightest grey level keeps the dots, and each 8-connected region above it becomes one
//! dot at its intensity-weighted centroid (weights: the opened grey levels), scored by
//! its summed intensity. The steps follow the description of PLUS's fiducial
//! segmentation (Carbajal et al. 2013; PLUS `Segmentation` parameters: opening circle
//! radius, threshold percent, clip rectangle); the code is this project's.

use crate::image::GrayView;

/// What the detector needs; [`DotParams::from_mm`] converts PLUS's millimetre settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DotParams {
    /// Radius of the opening's disc, px (0: no opening).
    pub opening_radius_px: usize,
    /// Threshold: this fraction of the way from the opened frame's minimum to its maximum.
    pub threshold_fraction: f64,
    /// Only this rectangle is searched: origin (x, y) and size (w, h), px; `None`: all.
    pub clip: Option<([usize; 2], [usize; 2])>,
}

impl DotParams {
    /// From PLUS's `Segmentation` settings: `MorphologicalOpeningCircleRadiusMm` over
    /// `ApproximateSpacingMmPerPixel` (whole pixels, rounded down), `ThresholdImagePercent`.
    pub fn from_mm(
        opening_radius_mm: f64,
        mm_per_px: f64,
        threshold_percent: f64,
        clip: Option<([usize; 2], [usize; 2])>,
    ) -> Self {
        let r = if mm_per_px > 0.0 && opening_radius_mm.is_finite() {
            (opening_radius_mm / mm_per_px).floor().clamp(0.0, 64.0) as usize
        } else {
            0
        };
        DotParams {
            opening_radius_px: r,
            threshold_fraction: (threshold_percent / 100.0).clamp(0.0, 1.0),
            clip,
        }
    }
}

impl Default for DotParams {
    /// PLUS's fCal defaults: 0.27 mm disc at 0.078 mm/px, 10 %.
    fn default() -> Self {
        DotParams::from_mm(0.27, 0.078, 10.0, None)
    }
}

/// One dot: centroid (px, x right, y down, pixel centres at whole numbers), summed
/// opened intensity and area.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dot {
    pub u: f64,
    pub v: f64,
    pub score: f64,
    pub area: usize,
}

/// Half-widths of the disc's rows: row dy spans x ± w[dy + r].
fn disc_rows(r: usize) -> Vec<usize> {
    let r2 = (r * r) as i64;
    (-(r as i64)..=r as i64)
        .map(|dy| {
            let mut w = 0i64;
            while (w + 1) * (w + 1) + dy * dy <= r2 {
                w += 1;
            }
            w as usize
        })
        .collect()
}

/// Grey erosion (`min`) or dilation (`max`) with the disc of radius `r`, over a
/// `w`×`h` plane; outside the plane counts as neutral (it never wins).
fn disc_filter(src: &[u8], w: usize, h: usize, r: usize, min: bool) -> Vec<u8> {
    let rows = disc_rows(r);
    let mut widths: Vec<usize> = rows.clone();
    widths.sort_unstable();
    widths.dedup();
    let pick = |a: u8, b: u8| if min { a.min(b) } else { a.max(b) };
    let neutral = if min { u8::MAX } else { 0 };
    // Horizontal filter for every distinct half-width.
    let horizontal: Vec<(usize, Vec<u8>)> = widths
        .iter()
        .map(|&hw| {
            let mut out = vec![neutral; w * h];
            for y in 0..h {
                let row = &src[y * w..(y + 1) * w];
                for x in 0..w {
                    let (a, b) = (x.saturating_sub(hw), (x + hw).min(w - 1));
                    out[y * w + x] = row[a..=b].iter().fold(neutral, |m, &p| pick(m, p));
                }
            }
            (hw, out)
        })
        .collect();
    let mut out = vec![neutral; w * h];
    for (k, &hw) in rows.iter().enumerate() {
        let dy = k as i64 - r as i64;
        let Some((_, hplane)) = horizontal.iter().find(|(x, _)| *x == hw) else {
            continue;
        };
        for y in 0..h {
            let sy = y as i64 + dy;
            if sy < 0 || sy >= h as i64 {
                continue;
            }
            let s = &hplane[sy as usize * w..(sy as usize + 1) * w];
            let o = &mut out[y * w..(y + 1) * w];
            for (d, &p) in o.iter_mut().zip(s) {
                *d = pick(*d, p);
            }
        }
    }
    out
}

/// The opened clip rectangle of `img`: erosion then dilation with the disc.
pub fn open(img: GrayView<'_>, p: &DotParams) -> (Vec<u8>, [usize; 2], [usize; 2]) {
    let (origin, size) = clip_of(img, p);
    let (w, h) = (size[0], size[1]);
    let mut plane = Vec::with_capacity(w * h);
    for y in origin[1]..origin[1] + h {
        let row = &img.data[y * img.width..(y + 1) * img.width];
        plane.extend_from_slice(&row[origin[0]..origin[0] + w]);
    }
    if p.opening_radius_px == 0 || w == 0 || h == 0 {
        return (plane, origin, size);
    }
    let eroded = disc_filter(&plane, w, h, p.opening_radius_px, true);
    (
        disc_filter(&eroded, w, h, p.opening_radius_px, false),
        origin,
        size,
    )
}

/// The clip rectangle cut to the image.
fn clip_of(img: GrayView<'_>, p: &DotParams) -> ([usize; 2], [usize; 2]) {
    match p.clip {
        Some((o, s)) => {
            let x0 = o[0].min(img.width);
            let y0 = o[1].min(img.height);
            let w = s[0].min(img.width - x0);
            let h = s[1].min(img.height - y0);
            ([x0, y0], [w, h])
        }
        None => ([0, 0], [img.width, img.height]),
    }
}

/// Every dot of the frame, brightest (highest score) first; ties in raster order.
pub fn detect_dots(img: GrayView<'_>, p: &DotParams) -> Vec<Dot> {
    let (plane, origin, [w, h]) = open(img, p);
    if plane.is_empty() {
        return Vec::new();
    }
    let (lo, hi) = plane
        .iter()
        .fold((u8::MAX, 0u8), |(a, b), &v| (a.min(v), b.max(v)));
    if hi == lo {
        return Vec::new();
    }
    let t = lo as f64 + p.threshold_fraction * (hi - lo) as f64;
    let above: Vec<bool> = plane.iter().map(|&v| v as f64 > t).collect();
    let mut seen = vec![false; w * h];
    let mut stack: Vec<usize> = Vec::new();
    let mut dots = Vec::new();
    for start in 0..w * h {
        if !above[start] || seen[start] {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let (mut sw, mut sx, mut sy, mut area) = (0.0f64, 0.0f64, 0.0f64, 0usize);
        while let Some(i) = stack.pop() {
            let (x, y) = (i % w, i / w);
            let v = plane[i] as f64;
            sw += v;
            sx += v * x as f64;
            sy += v * y as f64;
            area += 1;
            for ny in y.saturating_sub(1)..=(y + 1).min(h - 1) {
                for nx in x.saturating_sub(1)..=(x + 1).min(w - 1) {
                    let j = ny * w + nx;
                    if above[j] && !seen[j] {
                        seen[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        if sw > 0.0 {
            dots.push(Dot {
                u: origin[0] as f64 + sx / sw,
                v: origin[1] as f64 + sy / sw,
                score: sw,
                area,
            });
        }
    }
    dots.sort_by(|a, b| b.score.total_cmp(&a.score));
    dots
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::GrayImage;

    fn blob(img: &mut GrayImage, cx: f64, cy: f64, r: f64, peak: f64) {
        for y in 0..img.height {
            for x in 0..img.width {
                let d2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
                if d2 <= r * r {
                    let v = peak * (1.0 - d2 / (r * r) * 0.5);
                    let p = &mut img.data[y * img.width + x];
                    *p = (*p).max(v.round() as u8);
                }
            }
        }
    }

    #[test]
    fn disc_rows_are_a_disc() {
        assert_eq!(disc_rows(0), vec![0]);
        assert_eq!(disc_rows(1), vec![0, 1, 0]);
        assert_eq!(disc_rows(3), vec![0, 2, 2, 3, 2, 2, 0]);
    }

    #[test]
    fn opening_removes_thin_speckle_and_keeps_dots() {
        let mut img = GrayImage::new(60, 40);
        blob(&mut img, 20.3, 15.7, 6.0, 200.0);
        blob(&mut img, 45.0, 28.0, 5.0, 120.0);
        // Thin bright speckle: a 1-px line and single pixels.
        for x in 5..55 {
            img.data[35 * 60 + x] = 250;
        }
        img.data[3 * 60 + 50] = 255;
        let p = DotParams {
            opening_radius_px: 3,
            threshold_fraction: 0.1,
            clip: None,
        };
        let dots = detect_dots((&img).into(), &p);
        assert_eq!(dots.len(), 2, "{dots:?}");
        // A symmetric blob's centroid is its centre.
        assert!(
            (dots[0].u - 20.3).abs() < 0.35 && (dots[0].v - 15.7).abs() < 0.35,
            "{dots:?}"
        );
        assert!((dots[1].u - 45.0).abs() < 1e-9 && (dots[1].v - 28.0).abs() < 1e-9);
        assert!(dots[0].score > dots[1].score);
        // Without the opening the speckle is found too.
        let raw = detect_dots(
            (&img).into(),
            &DotParams {
                opening_radius_px: 0,
                ..p
            },
        );
        assert!(raw.len() > 2);
    }

    #[test]
    fn clip_rectangle_limits_the_search() {
        let mut img = GrayImage::new(60, 40);
        blob(&mut img, 10.0, 10.0, 5.0, 200.0);
        blob(&mut img, 45.0, 28.0, 5.0, 200.0);
        let p = DotParams {
            opening_radius_px: 2,
            threshold_fraction: 0.1,
            clip: Some(([30, 15], [30, 25])),
        };
        let dots = detect_dots((&img).into(), &p);
        assert_eq!(dots.len(), 1);
        assert!((dots[0].u - 45.0).abs() < 1e-9 && (dots[0].v - 28.0).abs() < 1e-9);
        // A rectangle beyond the image is cut to it; a flat frame has no dots.
        let far = DotParams {
            clip: Some(([100, 100], [10, 10])),
            ..p
        };
        assert!(detect_dots((&img).into(), &far).is_empty());
        assert!(detect_dots((&GrayImage::new(8, 8)).into(), &p).is_empty());
    }
}
