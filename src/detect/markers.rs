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
use crate::image::{GrayImage, GrayView};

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
    /// Least streak contrast, whole grey levels.
    pub min_contrast: u32,
}

impl MarkerParams {
    pub fn new(ball_radius_mm: f64, mm_per_px: [f64; 2], max_markers: usize) -> Self {
        MarkerParams {
            radius_px: [ball_radius_mm / mm_per_px[0], ball_radius_mm / mm_per_px[1]],
            max_markers,
            min_contrast: 25,
        }
    }
}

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
    /// Two peaks closer than this along u *and* along v are one.
    pub sep_x: usize,
    pub sep_y: usize,
}

impl StreakBoxes {
    pub fn of(p: &MarkerParams) -> Self {
        let tall = (p.radius_px[1] * 3.0).round().max(3.0) as usize;
        StreakBoxes {
            half: (p.radius_px[0] * 0.5).round().max(1.0) as usize,
            gap: (p.radius_px[0] * 1.2).round().max(2.0) as usize,
            flank: (p.radius_px[0]).round().max(1.0) as usize,
            tall,
            sep_x: (2.0 * p.radius_px[0]).ceil().max(0.0) as usize,
            sep_y: 2 * tall,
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

    /// Whether the boxes fit in a `w × h` frame at all.
    pub fn fits(&self, w: usize, h: usize) -> bool {
        w > 2 * self.reach() + 1 && h > self.tall
    }
}

/// Every `SAMPLE_STRIDE`-th pixel (row-major index) enters the robust statistics.
pub const SAMPLE_STRIDE: usize = 7;
/// Histogram bins of the response in whole grey levels, `[-256, 256)`.
pub const RESPONSE_BINS: usize = 512;
/// The threshold is the median plus `MAD_SCALE_E4 / 10⁴` MADs (8 × 1.4826: eight
/// standard deviations of a Gaussian).
pub const MAD_SCALE_E4: i64 = 118_608;

/// The streak response numerators (see [`StreakBoxes::denominator`]); zero where the
/// boxes leave the image. Integer sums only, so the GPU twin is exact.
pub fn streak_response<'a>(img: impl Into<GrayView<'a>>, b: &StreakBoxes) -> Vec<i64> {
    let img: GrayView<'_> = img.into();
    let (w, h) = (img.width, img.height);
    let mut r = vec![0i64; w * h];
    if !b.fits(w, h) {
        return r;
    }
    // Row by row: the column sums over `tall` rows from this row (updated incrementally),
    // their running sums along the row, then every box sum from two of those.
    let mut col: Vec<i64> = (0..w)
        .map(|x| (0..b.tall).map(|y| img.data[y * w + x] as i64).sum())
        .collect();
    let mut run = vec![0i64; w + 1];
    let (cn, fn_) = (b.centre_n(), b.flank_n());
    let reach = b.reach();
    for y in 0..h - b.tall {
        if y > 0 {
            let (add, sub) = (
                &img.data[(y + b.tall - 1) * w..][..w],
                &img.data[(y - 1) * w..][..w],
            );
            for x in 0..w {
                col[x] += add[x] as i64 - sub[x] as i64;
            }
        }
        for x in 0..w {
            run[x + 1] = run[x] + col[x];
        }
        let boxed = |x0: usize, x1: usize| run[x1 + 1] - run[x0];
        let row = &mut r[y * w..(y + 1) * w];
        for x in reach..w - reach {
            let c = boxed(x - b.half, x + b.half);
            let left = boxed(x - reach, x - b.gap - 1);
            let right = boxed(x + b.gap + 1, x + reach);
            // Both flanks must be darker: a one-sided edge (a shadow beside tissue) is not a streak.
            row[x] = c * fn_ - left.max(right) * cn;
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
    let w = img.width;
    let resp = streak_response(img, &b);
    let den = b.denominator();
    let thr = threshold_from_histogram(&response_histogram(&resp, den), p.min_contrast) * den;
    let mut cands: Vec<Peak> = resp
        .iter()
        .enumerate()
        .filter(|(_, &r)| r > thr)
        .map(|(i, &r)| Peak {
            response: r,
            x: i % w,
            y: i / w,
        })
        .collect();
    cands.sort_by(|a, b| {
        b.response
            .cmp(&a.response)
            .then((a.y, a.x).cmp(&(b.y, b.x)))
    });
    let mut peaks: Vec<Peak> = Vec::new();
    for c in cands {
        if peaks.len() >= limit {
            break;
        }
        if peaks
            .iter()
            .all(|q| q.x.abs_diff(c.x) > b.sep_x || q.y.abs_diff(c.y) > b.sep_y)
        {
            peaks.push(c);
        }
    }
    peaks
}

/// How many streak peaks are refined for `max_markers` markers.
pub fn peak_limit(max_markers: usize) -> usize {
    4 * max_markers.max(1)
}

/// Bright-sphere markers in one frame, strongest first, at most `max_markers`.
/// Takes a `&GrayImage` or a [`GrayView`] (pixels in place, e.g. in shared memory).
pub fn detect_markers<'a>(img: impl Into<GrayView<'a>>, p: &MarkerParams) -> Vec<Detection> {
    let img: GrayView<'_> = img.into();
    let den = StreakBoxes::of(p).denominator() as f64;
    let mut out: Vec<Detection> = streak_peaks(img, p, peak_limit(p.max_markers))
        .iter()
        .filter_map(|pk| {
            refine(img, p, pk.x, pk.y).map(|(u, v)| Detection {
                u,
                v,
                score: pk.response as f64 / den,
            })
        })
        .collect();
    out.truncate(p.max_markers);
    out
}

/// Re-centring rounds of the lateral centroid (shaders/markers.wgsl uses the same).
pub const CENTRING_ROUNDS: usize = 4;

/// Sub-pixel ball centre near a streak candidate whose box top is at `(x, y)`.
fn refine(img: GrayView<'_>, p: &MarkerParams, x: usize, y: usize) -> Option<(f64, f64)> {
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

    // Lateral centre: centroid of the top of the streak, window ±ru, re-centred a fixed
    // number of times (no early stop: a stop rule at a threshold would let the f32 GPU
    // twin stop a round earlier or later than this on the same frame).
    let mut u = x as f64;
    let mut v_top = y as f64;
    for _ in 0..CENTRING_ROUNDS {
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
        u = sx / sw;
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

/// ORB features the paper's extraction asks for (§6.3).
pub const PAPER_ORB_FEATURES: usize = 10;

/// The paper's extraction (§6.3): ORB with 10 features, then [`orb_markers`].
pub fn paper_orb_markers(img: &GrayImage, max_markers: usize, merge_px: f64) -> Vec<Detection> {
    orb_markers(
        &orb::detect_and_compute(img, PAPER_ORB_FEATURES).keypoints,
        max_markers,
        merge_px,
    )
}

/// Keypoints closer than `merge_px` are one highlight and averaged; the `max_markers`
/// highlights with the largest summed response are kept. Positions are the averaged
/// keypoints, as printed (no correction from the near-surface echo to the ball centre).
pub fn orb_markers(kps: &[orb::Keypoint], max_markers: usize, merge_px: f64) -> Vec<Detection> {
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
