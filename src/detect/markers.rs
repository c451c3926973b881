//! Steel-ball marker detection in B-mode speckle (SPEC §4).
//!
//! A 2 mm ball shows as a bright echo from its near surface, one radius above its
//! centre, then a vertical comet tail of reverberations and a shadow. The detector:
//!
//! 1. **Streak response** from an integral image: the mean of a box one ball radius
//!    wide and three radii tall hanging below each pixel, minus the mean of the brighter
//!    of the two flanking boxes at the same depth. Horizontal structures (the skin line,
//!    the gel boundary) cancel, a one-sided edge does not pass, speckle averages out; a
//!    comet tail stands out.
//! 2. **Candidates**: local maxima above a robust threshold (median + 8 MAD of the
//!    response, and at least [`MarkerParams::min_contrast`] grey levels), greedy
//!    non-maximum suppression over one ball width × three radii.
//! 3. **Sub-pixel centre**: the lateral position is the background-subtracted centroid
//!    of the top of the streak, re-centred until it settles; the near-surface echo is
//!    the brightest point of the streak's column profile, refined by a parabola (log
//!    compression makes a Gaussian echo an exact parabola); the centre is that echo
//!    moved down by the ball's radius.
//!
//! The paper's own extraction (ORB with 10 features, close highlights merged by
//! averaging) is [`paper_orb_markers`].

use crate::detect::orb;
use crate::image::GrayImage;

/// Which marker detector runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Detector {
    /// The bright-sphere detector of this module (default).
    Markers,
    /// The paper's ORB-based extraction (§6.3).
    Orb,
}

impl Detector {
    pub fn name(self) -> &'static str {
        match self {
            Detector::Markers => "markers",
            Detector::Orb => "orb",
        }
    }
}

/// A detected marker: ball-centre pixel position and a detector-specific strength.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    pub u: f64,
    pub v: f64,
    pub score: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkerParams {
    /// Ball radius in pixels along u and v (from its radius in mm and mm/px).
    pub radius_px: [f64; 2],
    /// How many markers to return at most (the strongest).
    pub max_markers: usize,
    /// Least streak contrast, grey levels.
    pub min_contrast: f64,
}

impl MarkerParams {
    pub fn new(ball_radius_mm: f64, mm_per_px: [f64; 2], max_markers: usize) -> Self {
        MarkerParams {
            radius_px: [ball_radius_mm / mm_per_px[0], ball_radius_mm / mm_per_px[1]],
            max_markers,
            min_contrast: 25.0,
        }
    }
}

/// Integral image with a zero first row and column.
struct Integral {
    w: usize,
    sums: Vec<u32>,
}

impl Integral {
    fn new(img: &GrayImage) -> Self {
        let w = img.width + 1;
        let mut sums = vec![0u32; w * (img.height + 1)];
        for y in 0..img.height {
            let mut row = 0u32;
            for x in 0..img.width {
                row += img.data[y * img.width + x] as u32;
                sums[(y + 1) * w + x + 1] = sums[y * w + x + 1] + row;
            }
        }
        Integral { w, sums }
    }

    /// Sum over `[x0, x1) × [y0, y1)`.
    #[inline]
    fn sum(&self, x0: usize, y0: usize, x1: usize, y1: usize) -> u32 {
        let w = self.w;
        self.sums[y1 * w + x1] + self.sums[y0 * w + x0]
            - self.sums[y0 * w + x1]
            - self.sums[y1 * w + x0]
    }
}

/// The streak response map (see the module docs); zero where the boxes leave the image.
fn streak_response(img: &GrayImage, p: &MarkerParams) -> (Vec<f32>, usize, usize) {
    let (w, h) = (img.width, img.height);
    let half = (p.radius_px[0] * 0.5).round().max(1.0) as usize; // centre box half-width
    let gap = (p.radius_px[0] * 1.2).round().max(2.0) as usize; // flank offset
    let flank = (p.radius_px[0]).round().max(1.0) as usize; // flank width
    let tall = (p.radius_px[1] * 3.0).round().max(3.0) as usize;
    let ii = Integral::new(img);
    let mut r = vec![0f32; w * h];
    let reach = gap + flank;
    if w <= 2 * reach + 1 || h <= tall {
        return (r, half, tall);
    }
    let centre_n = ((2 * half + 1) * tall) as f32;
    let flank_n = (flank * tall) as f32;
    for y in 0..h - tall {
        for x in reach..w - reach {
            let c = ii.sum(x - half, y, x + half + 1, y + tall) as f32 / centre_n;
            let left = ii.sum(x - reach, y, x - gap, y + tall);
            let right = ii.sum(x + gap + 1, y, x + reach + 1, y + tall);
            // Both flanks must be darker: a one-sided edge (a shadow beside tissue) is not a streak.
            r[y * w + x] = c - left.max(right) as f32 / flank_n;
        }
    }
    (r, half, tall)
}

fn median(v: &mut [f32]) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    let m = v.len() / 2;
    v.select_nth_unstable_by(m, |a, b| a.total_cmp(b));
    v[m]
}

/// Bright-sphere markers in one frame, strongest first, at most `max_markers`.
pub fn detect_markers(img: &GrayImage, p: &MarkerParams) -> Vec<Detection> {
    let (w, h) = (img.width, img.height);
    let (resp, _, tall) = streak_response(img, p);
    // Robust statistics on a subsample.
    let mut sample: Vec<f32> = resp.iter().step_by(7).copied().collect();
    let med = median(&mut sample);
    let mut dev: Vec<f32> = sample.iter().map(|x| (x - med).abs()).collect();
    let mad = median(&mut dev) * 1.4826;
    let threshold = (med + 8.0 * mad).max(med + p.min_contrast as f32);

    let mut cands: Vec<(f32, usize, usize)> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let v = resp[y * w + x];
            if v > threshold {
                cands.push((v, x, y));
            }
        }
    }
    cands.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.2.cmp(&b.2)).then(a.1.cmp(&b.1)));
    let sep_x = (2.0 * p.radius_px[0]).ceil() as i64;
    let sep_y = tall as i64 * 2;
    let mut peaks: Vec<(f32, usize, usize)> = Vec::new();
    for c in cands {
        if peaks.iter().all(|q| {
            (q.1 as i64 - c.1 as i64).abs() > sep_x || (q.2 as i64 - c.2 as i64).abs() > sep_y
        }) {
            peaks.push(c);
            if peaks.len() >= 4 * p.max_markers.max(1) {
                break;
            }
        }
    }
    let mut out: Vec<Detection> = peaks
        .iter()
        .filter_map(|&(score, x, y)| {
            refine(img, p, x, y).map(|(u, v)| Detection {
                u,
                v,
                score: score as f64,
            })
        })
        .collect();
    out.truncate(p.max_markers);
    out
}

/// Sub-pixel ball centre near a streak candidate whose box top is at `(x, y)`.
fn refine(img: &GrayImage, p: &MarkerParams, x: usize, y: usize) -> Option<(f64, f64)> {
    let (w, h) = (img.width as i64, img.height as i64);
    let [ru, rv] = p.radius_px;
    let px = |x: i64, y: i64| img.data[(y.clamp(0, h - 1) * w + x.clamp(0, w - 1)) as usize] as f64;

    // Near-surface echo: the brightest row of the column profile around the box top.
    let col_profile = |u: f64, y0: i64, y1: i64| -> Vec<(i64, f64)> {
        let x0 = u.floor() as i64;
        let f = u - x0 as f64;
        (y0..=y1)
            .map(|yy| {
                let mut s = 0.0;
                for dx in -1..=1 {
                    s += (1.0 - f) * px(x0 + dx, yy) + f * px(x0 + dx + 1, yy);
                }
                (yy, s / 3.0)
            })
            .collect()
    };
    let y0 = y as i64 - (2.0 * rv).ceil() as i64;
    let y1 = y as i64 + (2.0 * rv).ceil() as i64;

    // Lateral centre: centroid of the top of the streak, window ±ru, re-centred.
    let mut u = x as f64;
    let mut v_top = y as f64;
    for _ in 0..4 {
        let prof = col_profile(u, y0.max(0), y1.min(h - 1));
        let (ypk, _) =
            prof.iter()
                .copied()
                .fold((y as i64, f64::MIN), |a, b| if b.1 > a.1 { b } else { a });
        v_top = ypk as f64;
        let rows = (ypk..=(ypk as f64 + rv).round() as i64).filter(|r| (0..h).contains(r));
        let lo = u - ru;
        let hi = u + ru;
        let mut cols: Vec<(f64, f64)> = Vec::new();
        for xx in lo.floor() as i64..=hi.ceil() as i64 {
            // Fractional coverage of the window at its two ends.
            let cover = ((xx as f64 + 0.5).min(hi) - (xx as f64 - 0.5).max(lo)).clamp(0.0, 1.0);
            let s: f64 = rows.clone().map(|r| px(xx, r)).sum();
            cols.push((xx as f64, s * cover));
        }
        let base = cols
            .iter()
            .map(|c| c.1)
            .fold(f64::MAX, f64::min)
            .min(f64::MAX);
        let (mut sw, mut sx) = (0.0, 0.0);
        for (xx, s) in &cols {
            let wgt = (s - base).max(0.0);
            sw += wgt;
            sx += wgt * xx;
        }
        if sw <= 0.0 {
            return None;
        }
        let nu = sx / sw;
        let moved = (nu - u).abs();
        u = nu;
        if moved < 0.01 {
            break;
        }
    }

    // Parabola through the peak row and its neighbours.
    let prof = col_profile(u, (v_top as i64 - 1).max(0), (v_top as i64 + 1).min(h - 1));
    if prof.len() == 3 {
        let (a, b, c) = (prof[0].1, prof[1].1, prof[2].1);
        let denom = a - 2.0 * b + c;
        if denom < 0.0 {
            v_top += (0.5 * (a - c) / denom).clamp(-0.5, 0.5);
        }
    }
    let v = v_top + rv;
    (u.is_finite() && v.is_finite()).then_some((u, v))
}

/// The paper's extraction (§6.3): ORB with 10 features; keypoints closer than
/// `merge_px` are one highlight and averaged; the `max_markers` highlights with the
/// largest summed response are kept. Positions are the averaged keypoints, as printed
/// (no correction from the near-surface echo to the ball centre).
pub fn paper_orb_markers(img: &GrayImage, max_markers: usize, merge_px: f64) -> Vec<Detection> {
    let kps = orb::detect_and_compute(img, 10).keypoints;
    // Single-linkage clusters.
    let n = kps.len();
    let mut label: Vec<usize> = (0..n).collect();
    fn find(l: &mut [usize], i: usize) -> usize {
        let mut i = i;
        while l[i] != i {
            l[i] = l[l[i]];
            i = l[i];
        }
        i
    }
    for i in 0..n {
        for j in i + 1..n {
            let (dx, dy) = ((kps[i].x - kps[j].x) as f64, (kps[i].y - kps[j].y) as f64);
            if (dx * dx + dy * dy).sqrt() < merge_px {
                let (a, b) = (find(&mut label, i), find(&mut label, j));
                label[a.max(b)] = a.min(b);
            }
        }
    }
    let mut groups: std::collections::BTreeMap<usize, (f64, f64, f64, usize)> = Default::default();
    for (i, k) in kps.iter().enumerate() {
        let g = groups
            .entry(find(&mut label, i))
            .or_insert((0.0, 0.0, 0.0, 0));
        g.0 += k.x as f64;
        g.1 += k.y as f64;
        g.2 += k.response as f64;
        g.3 += 1;
    }
    let mut out: Vec<Detection> = groups
        .values()
        .map(|&(sx, sy, sr, c)| Detection {
            u: sx / c as f64,
            v: sy / c as f64,
            score: sr,
        })
        .collect();
    out.sort_by(|a, b| b.score.total_cmp(&a.score));
    out.truncate(max_markers);
    out
}
