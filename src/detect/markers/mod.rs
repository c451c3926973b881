//! Steel-ball marker detection in B-mode speckle (docs/detector.md): the detector's
//! parameters and [`detect_markers`] here, steps 1–2 in `streak.rs`, step 3 in
//! `centre.rs`. Uses the image, the recording's geometry and ORB (the paper's extraction).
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
//!    greedy non-maximum suppression over two radii across and seven radii below (one
//!    ball's echo and tail are one candidate; an echo above a stronger peak is kept);
//!    [`CANDIDATES_PER_MARKER`] per ball are kept, the curve's spacings pick the subset
//!    ([`crate::calibrate::assign_frame`]).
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

mod centre;
mod streak;
mod sweep;

use centre::refine;
pub use centre::{
    reverb_period_px, RefineWindow, BELOW_RADII, CENTRING_ROUNDS, EDGE_LEVELS, FLAT_LEVELS,
};
pub use streak::{
    peak_limit, reference_candidates, response_bin, response_histogram, streak_peaks,
    streak_response, threshold_from_histogram, Peak, StreakBoxes, BOX_RADII, MAD_SCALE_E4,
    MAX_PEAKS, RESPONSE_BINS, SAMPLE_STRIDE, SEARCH_UP_RADII,
};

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
            (markers * CANDIDATES_PER_MARKER)
                .min(MAX_CANDIDATES)
                .max(markers),
        )
    }
}

/// The smallest ball radius the detector looks for, pixels: a ball smaller than a pixel
/// is not seen.
pub const MIN_RADIUS_PX: f64 = 0.5;
/// The largest, pixels (a 1 mm ball at 0.008 mm a pixel).
pub const MAX_RADIUS_PX: f64 = 128.0;

/// Candidates the detector returns per ball of the curve (the strongest first): real
/// tissue below the skin holds dozens of short bright streaks as strong as a dim ball's
/// echo (a fibre, a bone's surface), so the curve's spacings pick among many.
pub const CANDIDATES_PER_MARKER: usize = 16;
/// Candidates per frame at most (a curve with more balls gets one per ball).
pub const MAX_CANDIDATES: usize = 64;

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

/// A refined centre inside the suppression window of a stronger one (`(u0, v0)`: from
/// [`StreakBoxes::tall`] above it to [`StreakBoxes::sep_y`] below) is that ball again (a
/// peak deep in a comet tail whose refinement climbed to the same echo): the stronger is
/// kept. The shader compares the same way in f32.
pub fn same_ball(b: &StreakBoxes, u0: f64, v0: f64, u1: f64, v1: f64) -> bool {
    b.within(u1 - u0, v1 - v0)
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
