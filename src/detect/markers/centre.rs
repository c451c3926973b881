//! Step 3 of the detector ([`super`]): a candidate's sub-pixel centre from its echo's own
//! shape (the cap's run of rows, its row by parabola or plateau edges, its column by a
//! symmetric centroid), moved down by the ball's radius. Uses the detector's parameters,
//! its boxes ([`super::streak`]) and the image only.

use super::streak::{StreakBoxes, SEARCH_UP_RADII};
use super::MarkerParams;
use crate::image::GrayView;

/// Re-centring rounds of the lateral centroid (shaders/markers.wgsl uses the same).
pub const CENTRING_ROUNDS: usize = 4;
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
/// long from its leading edge; so is a plateau whose trailing edge the profile does not
/// reach (it ran into its tail or a saturated tissue band right under the skin).
/// `level2 = bg + peak` is twice the run's half level.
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
    // A plateau still flat at the window's end is longer than a cap alone makes (the
    // window reaches 1.5 radii below the box): its tail, or tissue it runs into.
    let open = trail + 1 >= n;
    let tail = b > beyond || below || open;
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
pub(super) fn refine(
    img: GrayView<'_>,
    p: &MarkerParams,
    x: usize,
    y: usize,
) -> Option<(f64, f64)> {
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
    // Each column's sum over rows `rows`, for the columns `from..from + n` (clamped at
    // the image's edges as `px` is).
    let col_sums = |rows: std::ops::RangeInclusive<i64>, from: i64, n: usize| -> Vec<i64> {
        (from..from + n as i64)
            .map(|c| rows.clone().map(|r| px(c, r)).sum())
            .collect()
    };
    // The brightest band of three columns over the cap's rows, within `reach` of `x`.
    let cap_rows = (win.top + a0 as i64)..=(win.top + b0 as i64);
    let first = x as i64 - reach;
    let sums = col_sums(cap_rows, first - 1, 2 * rw.reach + 3);
    let mut xc = first;
    let mut best = i64::MIN;
    for (i, three) in sums.windows(3).enumerate() {
        let s = three[0] + three[1] + three[2];
        if s > best {
            best = s;
            xc = first + i as i64;
        }
    }
    column_sums(img, xc, win, &mut prof);
    let (a, b, bg, peak) = cap_run(&prof, box0, box1, gap)?;
    let v = win.top as f64 + echo_row(&prof, a, b, reverb_period_px(p), bg + peak) + rv;

    let rows = (win.top + a as i64)..=(win.top + b as i64);
    // The centroid's window stays within a radius of the echo's column (the columns the
    // rounds can reach are summed once; any beyond, summed when asked).
    let span = reach + ru.ceil() as i64 + 1;
    let cached = col_sums(rows.clone(), xc - span, 2 * span as usize + 1);
    let col = |c: i64| -> i64 {
        match cached.get((c - (xc - span)) as usize) {
            Some(&v) if c >= xc - span => v,
            _ => rows.clone().map(|r| px(c, r)).sum(),
        }
    };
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A clipped plateau seen whole is read at the midpoint of its edges; one still flat
    /// at the profile's end (a saturated band under the skin, or its tail) is taken one
    /// tail period long from its leading edge, not to the window's end.
    #[test]
    fn a_plateau_without_its_trailing_edge_is_one_period_long() {
        let period = 4.0;
        // Background 30, edge rows 10 (300) and 11 (600): the leading edge at 6 levels
        // below the top (759) is 11 + (759 − 600)/(765 − 600).
        let mut whole = vec![30i64; 30];
        whole[10] = 300;
        whole[11] = 600;
        for r in 12..16 {
            whole[r] = 765;
        }
        whole[16] = 600;
        let lead = 11.0 + (759.0 - 600.0) / (765.0 - 600.0);
        let trail = 15.0 + (765.0 - 759.0) / (765.0 - 600.0);
        let level2 = 30 + 765;
        let got = echo_row(&whole, 10, 16, period, level2);
        assert!((got - 0.5 * (lead + trail)).abs() < 1e-9, "{got}");

        let mut open = whole.clone();
        for r in 16..30 {
            open[r] = 765;
        }
        let got = echo_row(&open, 10, 29, period, level2);
        assert!((got - (lead + 0.5 * period)).abs() < 1e-9, "{got}");
    }
}
