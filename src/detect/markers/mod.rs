//! Steel-ball marker detection in B-mode speckle (docs/detector.md).
//!
//! A steel ball shows as a bright echo from its near surface, about one radius above its
//! centre, often followed by a vertical comet tail of reverberations and a shadow. At
//! clinical gains the echo clips into a plateau several rows tall; at low frequency it
//! merges with the tail; above it may lie gel (dark) or tissue (speckle). The detector
//! relies on none of the tail, the background or an unclipped peak:
//!
//! 1. **Streak response** from an integral image, at every box top: the mean of a box
//!    one ball radius wide and a quarter radius tall ([`BOX_RADII`]) minus the brightest
//!    of its three neighbours — the two flanks at the same depth and the box half a
//!    radius above. Horizontal structures (skin, gel boundary) and one-sided edges fail,
//!    a tail below the echo's top fails the box above; integer sums, so the GPU twin is
//!    exact.
//! 2. **Candidates**: local maxima above a robust threshold (median + 3σ from the MAD of
//!    a sample of the response, and at least [`MarkerParams::min_contrast`] grey levels),
//!    greedy non-maximum suppression over two radii × seven radii (one ball's echo and
//!    tail are one candidate); [`CANDIDATES_PER_MARKER`] per ball are kept, the curve's
//!    spacings pick the subset ([`crate::calibrate::assign_frame`]).
//! 3. **Sub-pixel centre** (`refine`) from the echo's own shape in a profile of
//!    three-column sums: the run of rows at least half-way from the background to the
//!    peak, walked up to the cap above a brighter tail (`cap_run`); its row from a
//!    parabola when the top is narrow, the midpoint of edges fitted a fixed level below
//!    the top when it is clipped flat (`echo_row`); its column from a symmetric
//!    centroid above half-way across the echo's rows. The centre is that echo moved down
//!    by `ball_radius_mm`.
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
    /// The radius in pixels is held to [`MIN_RADIUS_PX`, `MAX_RADIUS_PX`] (what
    /// `dataset.json` may give; the boxes' integer sums stay far from overflow).
    pub fn new(ball_radius_mm: f64, mm_per_px: [f64; 2], max_markers: usize) -> Self {
        let px = |k: f64| {
            let r = ball_radius_mm / k;
            if r.is_finite() {
                r.clamp(MIN_RADIUS_PX, MAX_RADIUS_PX)
            } else {
                MAX_RADIUS_PX
            }
        };
        MarkerParams {
            radius_px: [px(mm_per_px[0]), px(mm_per_px[1])],
            max_markers,
            min_contrast: 25,
        }
    }

    /// For a dataset's frames of a curve with `markers` balls: its ball radius and pixel
    /// size, and [`CANDIDATES_PER_MARKER`] candidates per ball (the identity assignment
    /// keeps the subset whose spacings match the curve's, see
    /// [`crate::calibrate::assign_frame`]).
    pub fn of(meta: &crate::recording::DatasetMeta, markers: usize) -> Self {
        Self::new(
            meta.ball_radius_mm,
            meta.image.mm_per_px,
            markers * CANDIDATES_PER_MARKER,
        )
    }
}

/// The smallest ball radius the detector looks for, pixels: a ball smaller than a pixel
/// is not seen.
pub const MIN_RADIUS_PX: f64 = 0.5;
/// The largest, pixels (a 1 mm ball at 0.008 mm a pixel).
pub const MAX_RADIUS_PX: f64 = 128.0;

/// Candidates the detector returns per ball of the curve (the strongest first).
pub const CANDIDATES_PER_MARKER: usize = 3;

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
    /// Two peaks closer than this along u *and* along v are one.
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
    let b = StreakBoxes::of(p);
    let mut out: Vec<Detection> = Vec::new();
    for pk in streak_peaks(img, p, peak_limit(p.max_markers)) {
        if out.len() >= p.max_markers {
            break;
        }
        let Some((u, v)) = refine(img, p, pk.x, pk.y) else {
            continue;
        };
        if out.iter().any(|d| same_ball(&b, d.u, d.v, u, v)) {
            continue;
        }
        out.push(Detection {
            u,
            v,
            score: pk.response as f64 / den,
        });
    }
    out
}

/// Two refined centres inside one suppression window are one ball (a peak deep in a
/// comet tail whose refinement climbed to the same echo): the stronger is kept. The
/// shader compares the same way in f32.
pub fn same_ball(b: &StreakBoxes, u0: f64, v0: f64, u1: f64, v1: f64) -> bool {
    (u0 - u1).abs() <= b.sep_x as f64 && (v0 - v1).abs() <= b.sep_y as f64
}

/// Re-centring rounds of the lateral centroid (shaders/markers.wgsl uses the same).
pub const CENTRING_ROUNDS: usize = 4;
/// The refinement looks this many ball radii above a candidate's box for the top of its
/// echo (a comet tail can be brighter deep down than at its top), and one ball's echo
/// and tail are one candidate over this height: twelve reverberations reach 6.3 radii.
pub const SEARCH_UP_RADII: f64 = 7.0;
/// ... and this many below the box's top row (more than the comet tail's period, 0.52
/// radii, so that a plateau as long is seen whole).
pub const BELOW_RADII: f64 = 1.5;
/// Two samples of a profile of three-column sums within this many levels (one grey level
/// per column) are one flat top: a clipped plateau.
pub const FLAT_LEVELS: i64 = 3;
/// A plateau's edges are taken this many levels (two grey levels per column) below its top.
pub const EDGE_LEVELS: i64 = 6;

/// The refinement's extents (the shader takes them from here).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RefineWindow {
    /// Rows above and below a candidate's box top.
    pub up: usize,
    pub down: usize,
    /// The most rows between two runs of one echo (its cap and its comet tail).
    pub gap: usize,
    /// Columns either side of the candidate where the echo's column is looked for.
    pub reach: usize,
}

impl RefineWindow {
    pub fn of(p: &MarkerParams) -> Self {
        let [ru, rv] = p.radius_px;
        RefineWindow {
            up: (SEARCH_UP_RADII * rv).ceil() as usize,
            // Below the box far enough to see a plateau longer than the tail's period.
            down: StreakBoxes::of(p).tall + (BELOW_RADII * rv).ceil() as usize,
            gap: (rv.ceil() as usize).max(2),
            reach: ru.ceil().max(1.0) as usize,
        }
    }
}

/// Rows of the refinement's column profile, from the window's top.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Window {
    top: i64,
    bottom: i64,
}

/// The three-column sums of rows `win` about column `xi`: integers, so that every
/// decision below is exact (the f32 GPU twin makes the same ones).
fn column_sums(img: GrayView<'_>, xi: i64, win: Window, out: &mut Vec<i64>) {
    let (w, h) = (img.width as i64, img.height as i64);
    out.clear();
    for y in win.top..=win.bottom {
        let yc = y.clamp(0, h - 1);
        let mut s = 0i64;
        for dx in -1..=1 {
            s += img.data[(yc * w + (xi + dx).clamp(0, w - 1)) as usize] as i64;
        }
        out.push(s);
    }
}

/// The k-th smallest of `xs` (0-based).
fn kth_smallest(xs: &[i64], k: usize) -> i64 {
    let mut v = xs.to_vec();
    let k = k.min(v.len().saturating_sub(1));
    *v.select_nth_unstable(k).1
}

/// The near-surface echo's rows in a profile (indices into `prof`, window rows from
/// `win.top`): the brightest row of the candidate's box rows `[box0, box1]` (the upper
/// one on ties); the background, the lower quartile of the rows above it; the run of
/// rows at least half-way from the background to that peak around it; then, upwards,
/// every run within `gap` rows whose own top reaches three quarters of the way (the
/// cap's echo above its comet tail). Returns (first row, last row, background, peak).
fn cap_run(prof: &[i64], box0: usize, box1: usize, gap: usize) -> Option<(usize, usize, i64, i64)> {
    let box1 = box1.min(prof.len() - 1);
    let mut pk = box0;
    for r in box0..=box1 {
        if prof[r] > prof[pk] {
            pk = r;
        }
    }
    let s_pk = prof[pk];
    let above = &prof[..pk];
    let bg = if above.len() >= 3 {
        kth_smallest(above, above.len() / 4)
    } else {
        prof.iter().copied().min().unwrap_or(0)
    };
    if s_pk <= bg {
        return None;
    }
    let half = |r: usize| 2 * prof[r] >= bg + s_pk;
    let strong = |r: usize| 4 * prof[r] >= bg + 3 * s_pk;
    let mut a = pk;
    while a > 0 && half(a - 1) {
        a -= 1;
    }
    loop {
        // The nearest run above within `gap` rows, taken when its top is strong.
        let lo = a.saturating_sub(gap);
        let Some(r) = (lo..a).rev().find(|&r| half(r)) else {
            break;
        };
        let mut top = r;
        while top > 0 && half(top - 1) {
            top -= 1;
        }
        if !(top..=r).any(strong) {
            break;
        }
        a = top;
    }
    let mut b = a;
    while b + 1 < prof.len() && half(b + 1) {
        b += 1;
    }
    Some((a, b, bg, s_pk))
}

/// Sub-pixel row (into `prof`) of the echo in rows `[a, b]`: the parabola through its
/// brightest row and the two beside it (log compression makes a Gaussian echo an exact
/// parabola); on a flat top (clipped), the midpoint of its two edges taken
/// [`EDGE_LEVELS`] below the top, each interpolated between the rows around it — but
/// when a comet tail follows (the run at half level goes on more than half a period past
/// the plateau, or starts again within two periods below the run), a plateau longer than
/// `period` rows (the tail's: it may hold the first reverberation) is taken as `period`
/// long from its leading edge. `level2 = bg + peak` is twice the run's half level.
fn echo_row(prof: &[i64], a: usize, b: usize, period: f64, level2: i64) -> f64 {
    let mut m = a;
    for r in a..=b {
        if prof[r] > prof[m] {
            m = r;
        }
    }
    let top = prof[m];
    let flat = |r: usize| prof[r] >= top - FLAT_LEVELS;
    let n = prof.len();
    let is_flat = (m > 0 && flat(m - 1)) || (m + 1 < n && flat(m + 1));
    if !is_flat {
        if m == 0 || m + 1 >= n {
            return m as f64;
        }
        let (p0, p1, p2) = (prof[m - 1] as f64, top as f64, prof[m + 1] as f64);
        let denom = p0 - 2.0 * p1 + p2;
        return m as f64 + (0.5 * (p0 - p2) / denom).clamp(-0.5, 0.5);
    }
    let level = top - EDGE_LEVELS;
    let mut lead = m;
    while lead > 0 && prof[lead - 1] >= level {
        lead -= 1;
    }
    let mut trail = m;
    while trail + 1 < n && prof[trail + 1] >= level {
        trail += 1;
    }
    let lead_at = if lead > 0 {
        let (lo, hi) = (prof[lead - 1] as f64, prof[lead] as f64);
        lead as f64 - 1.0 + (level as f64 - lo) / (hi - lo)
    } else {
        lead as f64
    };
    let trail_at = if trail + 1 < n {
        let (hi, lo) = (prof[trail] as f64, prof[trail + 1] as f64);
        trail as f64 + (hi - level as f64) / (hi - lo)
    } else {
        trail as f64
    };
    let half = |r: usize| 2 * prof[r] >= level2;
    let beyond = trail + (0.5 * period).ceil() as usize;
    let below = ((b + 1)..n.min(b + 1 + (2.0 * period).ceil() as usize)).any(half);
    let tail = b > beyond || below;
    let length = trail_at - lead_at;
    lead_at + 0.5 * if tail { length.min(period) } else { length }
}

/// The comet tail's period in rows: a steel ball's internal reverberation repeats every
/// `2R · c_tissue / c_steel` of apparent depth (1540 and 5900 m/s).
pub fn reverb_period_px(p: &MarkerParams) -> f64 {
    2.0 * p.radius_px[1] * 1540.0 / 5900.0
}

/// Sub-pixel ball centre near a streak candidate whose box top is at `(x, y)`.
///
/// 1. The near-surface echo's rows (`cap_run`) in the profile of three-column sums at
///    the candidate's column;
/// 2. the echo's column: the brightest three-column band over those rows, within a
///    radius of the candidate (integers: the f32 GPU twin chooses the same);
/// 3. the echo's sub-pixel row (`echo_row`) in the profile at that column;
/// 4. the lateral centre: the centroid of the echo rows' column sums over a window one
///    radius either side, weighted by what rises above half-way between the dimmest and
///    the brightest column near the echo, re-centred [`CENTRING_ROUNDS`] times (a fixed
///    count; every step is continuous in the pixels, so f32 and f64 agree closely).
///
/// The ball's centre is the echo moved down by the radius.
fn refine(img: GrayView<'_>, p: &MarkerParams, x: usize, y: usize) -> Option<(f64, f64)> {
    let (w, h) = (img.width as i64, img.height as i64);
    let [ru, rv] = p.radius_px;
    let boxes = StreakBoxes::of(p);
    let px = |x: i64, y: i64| img.data[(y.clamp(0, h - 1) * w + x.clamp(0, w - 1)) as usize] as i64;
    let rw = RefineWindow::of(p);
    let win = Window {
        top: (y as i64 - rw.up as i64).max(0),
        bottom: (y as i64 + rw.down as i64).min(h - 1),
    };
    let box0 = (y as i64 - win.top) as usize;
    let box1 = box0 + boxes.tall - 1;
    let gap = rw.gap;
    let mut prof = Vec::new();
    column_sums(img, x as i64, win, &mut prof);
    let (a0, b0, _, _) = cap_run(&prof, box0, box1, gap)?;
    let reach = rw.reach as i64;
    let band = |c: i64, a: usize, b: usize| -> i64 {
        (a..=b)
            .map(|r| {
                (-1..=1)
                    .map(|dx| px(c + dx, win.top + r as i64))
                    .sum::<i64>()
            })
            .sum()
    };
    let mut xc = x as i64 - reach;
    let mut best = i64::MIN;
    for c in x as i64 - reach..=x as i64 + reach {
        let s = band(c, a0, b0);
        if s > best {
            best = s;
            xc = c;
        }
    }
    column_sums(img, xc, win, &mut prof);
    let (a, b, bg, peak) = cap_run(&prof, box0, box1, gap)?;
    let v = win.top as f64 + echo_row(&prof, a, b, reverb_period_px(p), bg + peak) + rv;

    let rows = (win.top + a as i64)..=(win.top + b as i64);
    let col = |c: i64| -> i64 { rows.clone().map(|r| px(c, r)).sum() };
    let near: Vec<i64> = (xc - reach..=xc + reach).map(col).collect();
    let floor = near.iter().copied().min().unwrap_or(0);
    let peak = near.iter().copied().max().unwrap_or(0);
    let base = 0.5 * (floor + peak) as f64;
    let mut u = xc as f64;
    for _ in 0..CENTRING_ROUNDS {
        let lo = u - ru;
        let hi = u + ru;
        let (mut sw, mut sx) = (0.0, 0.0);
        for xx in lo.floor() as i64..=hi.ceil() as i64 {
            // Fractional coverage of the window at its two ends.
            let cover = ((xx as f64 + 0.5).min(hi) - (xx as f64 - 0.5).max(lo)).clamp(0.0, 1.0);
            let wgt = (col(xx) as f64 - base).max(0.0) * cover;
            sw += wgt;
            sx += wgt * xx as f64;
        }
        if sw <= 0.0 {
            return None;
        }
        u = sx / sw;
    }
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
