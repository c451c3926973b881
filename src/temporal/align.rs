//! The lag that aligns the line's motion in the video with the probe's tracked motion
//! (docs/temporal.md, "Method"): the probe's position projected on its principal axis of
//! motion, read at each frame's timestamp less the lag (linear between tracker samples);
//! the line's row fitted to it, `row = a + b·position`, the cost `1 − r²` — the share of
//! the line's motion the tracker does not explain, whichever way the image's rows run
//! against the axis. Searched on a 1 ms grid over ±`max_lag_s`, the lowest valley
//! refined to a microsecond, the line of each frame (first the shallowest strong one:
//! a reflector's multiples lie deeper) re-chosen as the one the fit predicts (other
//! line-like echoes left out), the search repeated; a 95 % interval
//! from the lags each motion period gives on its own; every valley that fits reported,
//! with how many periods prefer it (the motion's half-period alias: the row running the
//! other way half a period later).

use crate::calibrate::stats::{median, t975};
use crate::error::{Error, Result};

use super::signal::{
    cost, fit, minimise, offset_cost, period_starts, principal_axis, robust_sd, scan, Motion,
};
use super::{TrackerTrack, VideoLines};

/// The search's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Options {
    /// The lag is searched within ±this, s (PLUS's `MaximumMovingLagSec`, 0.5 s).
    pub max_lag_s: f64,
}

impl Default for Options {
    fn default() -> Self {
        Options { max_lag_s: 0.5 }
    }
}

/// The largest `max_lag_s` taken.
pub const MAX_LAG_LIMIT_S: f64 = 5.0;
/// The coarse grid's step, s.
pub(super) const STEP_S: f64 = 0.001;
/// The refinement's tolerance, s.
pub(super) const TOLERANCE_S: f64 = 1e-6;
/// A frame is used only when the tracker has no gap longer than this within ± the search.
pub const MAX_GAP_S: f64 = 0.25;
/// Frames needed.
pub const MIN_FRAMES: usize = 20;
/// The probe's motion along its axis (mm), and the line's (rows), at least this.
pub const MIN_SWING_MM: f64 = 2.0;
pub const MIN_SWING_PX: f64 = 3.0;
/// Valleys of the cost below this (r² above a half) are reported.
const VALLEY_COST: f64 = 0.5;
/// A valley is the lowest point within this many grid steps either side.
const VALLEY_WINDOW: usize = 25;
/// Periods needed for an interval.
pub const MIN_PERIODS: usize = 3;
/// A frame whose nearest line is further than this many robust deviations (and 3 rows)
/// from the fit is left out.
const GATE_SIGMAS: f64 = 4.0;
const GATE_MIN_PX: f64 = 3.0;
/// The first choice of a frame's line: the shallowest of at least this share of the
/// strongest's support.
const FIRST_SHARE: f64 = 0.5;

/// A valley of the cost: a lag that aligns the signals, its correlation (signed: the
/// row's motion with or against the axis) and how many periods prefer it to the chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Valley {
    pub lag_s: f64,
    pub correlation: f64,
    pub periods_preferring: usize,
}

/// One motion period's own lag.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeriodLag {
    pub start_s: f64,
    pub end_s: f64,
    pub frames: usize,
    pub lag_s: f64,
}

/// The signals as aligned, per frame used (for the figure and the result).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Signals {
    pub timestamps_s: Vec<f64>,
    /// The line's row at the clip's middle column.
    pub video_px: Vec<f64>,
    /// The probe's position along the axis at the frame's timestamp, and at it less the lag.
    pub tracker_mm_as_stamped: Vec<f64>,
    pub tracker_mm_aligned: Vec<f64>,
}

/// The result (docs/temporal.md, "Result").
#[derive(Debug, Clone, PartialEq)]
pub struct Alignment {
    /// How late the frames' timestamps are against the tracker's (dataset.json's
    /// `tracker_lag_s`): the frame stamped `t` shows the probe where the tracker had it at
    /// `t − lag_s`. PLUS's `TrackerLagSec` is its negative.
    pub lag_s: f64,
    /// 95 % interval over the motion periods' own lags; `None` with fewer than
    /// [`MIN_PERIODS`].
    pub interval_s: Option<[f64; 2]>,
    /// The fit at the lag: correlation (signed), residual RMS and largest, mm along the
    /// axis, and the rows' scale against the motion (mm the probe moved per row).
    pub correlation: f64,
    pub residual_rms_mm: f64,
    pub residual_max_mm: f64,
    pub mm_per_row: f64,
    pub frames_used: usize,
    pub frames_without_line: usize,
    pub frames_off_line: usize,
    pub frames_outside_tracker: usize,
    /// The principal axis of the probe's motion (unit, the transform's "to" frame) and
    /// the motion's peak-to-peak along it; the line's, rows.
    pub axis: [f64; 3],
    pub swing_mm: f64,
    pub swing_rows: f64,
    /// The motion's median period and each period's lag.
    pub period_s: Option<f64>,
    pub periods: Vec<PeriodLag>,
    /// Every valley, the chosen first.
    pub valleys: Vec<Valley>,
    /// The coarse search: (lag, correlation) every grid step.
    pub profile: Vec<(f64, f64)>,
    pub signals: Signals,
    pub warnings: Vec<String>,
}

/// Finds the lag (module docs). Errors when too few frames overlap the tracker, when
/// the probe or the line barely moves, or when no frame has a line.
pub fn align(video: &VideoLines, tracker: &TrackerTrack, opts: &Options) -> Result<Alignment> {
    let max = opts.max_lag_s;
    if !(max > STEP_S && max <= MAX_LAG_LIMIT_S) {
        return Err(Error::Invalid(format!(
            "the lag's search range ±{max} s is not within ±{STEP_S}…{MAX_LAG_LIMIT_S} s"
        )));
    }
    let reach = reach(video, tracker, max)?;
    let (motion, axis, swing_mm) = motion_along_axis(video, tracker, &reach.used, max)?;
    let pick = settle_best(video, &reach.used, &motion, max);
    let (rows, ts) = chosen(video, &reach.used, &pick.choice);
    let frames_off_line = pick.choice.iter().filter(|c| c.is_none()).count();
    if rows.len() < MIN_FRAMES {
        return Err(Error::file(
            &video.path,
            format!(
                "only {} frames' lines follow the tracked motion ({frames_off_line} off it): at least {MIN_FRAMES} needed",
                rows.len()
            ),
        ));
    }
    let swing_rows =
        rows.iter().fold(f64::MIN, |a, &b| a.max(b)) - rows.iter().fold(f64::MAX, |a, &b| a.min(b));
    if swing_rows < MIN_SWING_PX {
        return Err(Error::file(
            &video.path,
            format!(
                "the line moved {swing_rows:.2} rows over the recording: at least {MIN_SWING_PX} needed (is the reflector in the clip?)"
            ),
        ));
    }
    let lag = pick.lag;
    let (r, a, b) = fit(&rows, &ts, &motion, lag);
    let resid_mm: Vec<f64> = rows
        .iter()
        .zip(&ts)
        .map(|(y, t)| (y - a - b * motion.at(t - lag)) / b.abs().max(1e-12))
        .collect();
    let residual_rms_mm =
        (resid_mm.iter().map(|e| e * e).sum::<f64>() / resid_mm.len() as f64).sqrt();
    let residual_max_mm = resid_mm.iter().fold(0f64, |m, e| m.max(e.abs()));
    let sig = Fitted {
        rows: &rows,
        ts: &ts,
        motion: &motion,
    };
    let lags = valley_lags(&pick.profile, &sig, lag);
    let (periods, prefer, period_s) = periods(&sig, &lags, b, max);
    let valleys: Vec<Valley> = lags
        .iter()
        .zip(&prefer)
        .map(|(&l, &p)| Valley {
            lag_s: l,
            correlation: fit(&rows, &ts, &motion, l).0,
            periods_preferring: p,
        })
        .collect();
    let mut warnings = Vec::new();
    let interval_s = interval(lag, &periods, &mut warnings);
    let off = [reach.without_line, frames_off_line, video.frames.len()];
    warn(&mut warnings, &valleys, periods.len(), off, r, max);
    let signals = Signals {
        timestamps_s: ts.clone(),
        video_px: rows.clone(),
        tracker_mm_as_stamped: ts.iter().map(|&t| motion.at(t)).collect(),
        tracker_mm_aligned: ts.iter().map(|t| motion.at(t - lag)).collect(),
    };
    Ok(Alignment {
        lag_s: lag,
        interval_s,
        correlation: r,
        residual_rms_mm,
        residual_max_mm,
        mm_per_row: 1.0 / b.abs().max(1e-12),
        frames_used: rows.len(),
        frames_without_line: reach.without_line,
        frames_off_line,
        frames_outside_tracker: reach.outside,
        axis,
        swing_mm,
        swing_rows,
        period_s,
        periods,
        valleys,
        profile: pick.profile,
        signals,
        warnings,
    })
}

/// The frames the search can use: a line, and the tracker around them throughout.
struct Reach {
    used: Vec<usize>,
    without_line: usize,
    outside: usize,
}

/// Which frames have a line and the tracker within ± the search around them with no
/// gap over [`MAX_GAP_S`]; an error naming both time spans when too few.
fn reach(video: &VideoLines, tracker: &TrackerTrack, max: f64) -> Result<Reach> {
    let tt = &tracker.timestamps_s;
    if tt.len() < 2 {
        return Err(Error::file(
            &tracker.path,
            format!(
                "{} valid {} samples: a temporal calibration needs the probe tracked",
                tt.len(),
                tracker.transform
            ),
        ));
    }
    let (t_first, t_last) = (tt[0], tt[tt.len() - 1]);
    let gaps: Vec<(f64, f64)> = tt
        .windows(2)
        .filter(|w| w[1] - w[0] > MAX_GAP_S)
        .map(|w| (w[0], w[1]))
        .collect();
    let covered = |t: f64| {
        t - max >= t_first
            && t + max <= t_last
            && gaps.iter().all(|&(a, b)| b <= t - max || a >= t + max)
    };
    let mut r = Reach {
        used: Vec::new(),
        without_line: 0,
        outside: 0,
    };
    for (i, f) in video.frames.iter().enumerate() {
        if !covered(f.timestamp_s) {
            r.outside += 1;
        } else if f.lines.is_empty() {
            r.without_line += 1;
        } else {
            r.used.push(i);
        }
    }
    if r.used.len() >= MIN_FRAMES {
        return Ok(r);
    }
    let span = |a: f64, b: f64| format!("{a:.3}…{b:.3} s");
    let v_span = match (video.frames.first(), video.frames.last()) {
        (Some(a), Some(b)) => span(a.timestamp_s, b.timestamp_s),
        _ => "none".into(),
    };
    Err(Error::file(
        &video.path,
        format!(
            "{} frames with a line inside the tracker's time ±{max} s (of {} valid; {} without a line, {} outside): at least {MIN_FRAMES} needed. Frames {v_span}, tracker {}{}",
            r.used.len(),
            video.frames.len(),
            r.without_line,
            r.outside,
            span(t_first, t_last),
            if gaps.is_empty() { String::new() } else { format!(" with {} gaps over {MAX_GAP_S} s", gaps.len()) }
        ),
    ))
}

/// The probe's position along its principal axis of motion (over the used frames' span
/// ± the search), the axis and the motion's peak-to-peak; an error when it barely moves.
fn motion_along_axis<'a>(
    video: &VideoLines,
    tracker: &'a TrackerTrack,
    used: &[usize],
    max: f64,
) -> Result<(Motion<'a>, [f64; 3], f64)> {
    let tt = &tracker.timestamps_s;
    let first = video.frames[used[0]].timestamp_s;
    let last = video.frames[used[used.len() - 1]].timestamp_s;
    let window: Vec<[f64; 3]> = tt
        .iter()
        .zip(&tracker.positions_mm)
        .filter(|(t, _)| (first - max..=last + max).contains(*t))
        .map(|(_, p)| *p)
        .collect();
    let (mean, axis) = principal_axis(&window);
    let along = |p: &[f64; 3]| (0..3).map(|k| (p[k] - mean[k]) * axis[k]).sum::<f64>();
    let (lo, hi) = window
        .iter()
        .map(along)
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
    let swing_mm = hi - lo;
    if swing_mm < MIN_SWING_MM {
        return Err(Error::file(
            &tracker.path,
            format!(
                "the probe moved {swing_mm:.2} mm along its principal axis over the video's frames: at least {MIN_SWING_MM} mm needed (move the probe up and down, ~1 s a period)"
            ),
        ));
    }
    let motion = Motion {
        t: tt,
        v: tracker.positions_mm.iter().map(along).collect(),
    };
    Ok((motion, axis, swing_mm))
}

/// The line of each frame: the one the fit predicts, from either of two first choices —
/// the strongest, or the shallowest of those at least half as strong (a reflector's
/// multiples lie deeper than it) — whichever fits better, unless it keeps fewer than four
/// frames in five of the other's on its line.
fn settle_best(video: &VideoLines, used: &[usize], motion: &Motion<'_>, max: f64) -> Settled {
    let strongest = |lines: &[super::Line]| {
        let top = lines.iter().fold(0f64, |m, l| m.max(l.support));
        lines.iter().position(|l| l.support >= top)
    };
    let shallowest = |lines: &[super::Line]| {
        let top = lines.iter().fold(0f64, |m, l| m.max(l.support));
        lines
            .iter()
            .enumerate()
            .filter(|(_, l)| l.support >= FIRST_SHARE * top)
            .min_by(|a, b| a.1.y_middle.total_cmp(&b.1.y_middle))
            .map(|(k, _)| k)
    };
    let first = |rule: &dyn Fn(&[super::Line]) -> Option<usize>| -> Vec<Option<usize>> {
        used.iter().map(|&i| rule(&video.frames[i].lines)).collect()
    };
    let [a, b] =
        [first(&strongest), first(&shallowest)].map(|c| settle(video, used, c, motion, max));
    let on = |s: &Settled| s.choice.iter().filter(|c| c.is_some()).count();
    let most = on(&a).max(on(&b)) as f64;
    let fair = |s: &Settled| on(s) as f64 >= 0.8 * most;
    if fair(&b) && (!fair(&a) || b.cost < a.cost) {
        b
    } else {
        a
    }
}

/// The chosen lines' rows, their frames' timestamps and the tracker's motion.
struct Fitted<'a> {
    rows: &'a [f64],
    ts: &'a [f64],
    motion: &'a Motion<'a>,
}

/// The chosen lag first, then every other valley of the coarse profile (cost below
/// [`VALLEY_COST`], the lowest within [`VALLEY_WINDOW`] steps, not cut off by the edge),
/// each refined.
fn valley_lags(profile: &[(f64, f64)], f: &Fitted<'_>, lag: f64) -> Vec<f64> {
    let costs: Vec<f64> = profile.iter().map(|p| 1.0 - p.1 * p.1).collect();
    let n = costs.len();
    let mut v: Vec<f64> = (VALLEY_WINDOW..n.saturating_sub(VALLEY_WINDOW))
        .filter(|&k| {
            costs[k] < VALLEY_COST
                && (k - VALLEY_WINDOW..=k + VALLEY_WINDOW).all(|j| j == k || costs[j] > costs[k])
        })
        .map(|k| {
            minimise(
                |l| cost(f.rows, f.ts, f.motion, l),
                profile[k - 1].0,
                profile[k + 1].0,
            )
        })
        .filter(|v| (v - lag).abs() > 2.0 * STEP_S)
        .collect();
    v.insert(0, lag);
    v
}

/// The motion's periods, each with its own lag (the row's scale `b`, and so its sign, the
/// recording's; the offset the period's own), how many periods prefer each valley's whole
/// model (lag, offset, scale) to the chosen one's, and the median period.
fn periods(
    f: &Fitted<'_>,
    lags: &[f64],
    b: f64,
    max: f64,
) -> (Vec<PeriodLag>, Vec<usize>, Option<f64>) {
    let (rows, ts, motion) = (f.rows, f.ts, f.motion);
    let lag = lags[0];
    let aligned: Vec<f64> = ts.iter().map(|t| motion.at(t - lag)).collect();
    let starts = period_starts(ts, &aligned);
    let lengths: Vec<f64> = starts.windows(2).map(|w| w[1] - w[0]).collect();
    let models: Vec<(f64, f64, f64)> = lags
        .iter()
        .map(|&l| {
            let (_, a, b) = fit(rows, ts, motion, l);
            (l, a, b)
        })
        .collect();
    let mut periods = Vec::new();
    let mut prefer = vec![0usize; lags.len()];
    for w in starts.windows(2) {
        let idx: Vec<usize> = (0..ts.len())
            .filter(|&i| ts[i] >= w[0] && ts[i] < w[1])
            .collect();
        if idx.len() < 5 {
            continue;
        }
        let pr: Vec<f64> = idx.iter().map(|&i| rows[i]).collect();
        let pt: Vec<f64> = idx.iter().map(|&i| ts[i]).collect();
        let q = 0.25 * (w[1] - w[0]);
        let own = scan(
            &|l: f64| offset_cost(&pr, &pt, motion, l, b),
            (lag - q).max(-max),
            (lag + q).min(max),
        );
        periods.push(PeriodLag {
            start_s: w[0],
            end_s: w[1],
            frames: idx.len(),
            lag_s: own,
        });
        let ssd = |&(l, a, b): &(f64, f64, f64)| {
            pr.iter()
                .zip(&pt)
                .map(|(y, t)| (y - a - b * motion.at(t - l)).powi(2))
                .sum::<f64>()
        };
        let chosen_ssd = ssd(&models[0]);
        for (k, m) in models.iter().enumerate().skip(1) {
            if ssd(m) < chosen_ssd {
                prefer[k] += 1;
            }
        }
    }
    (periods, prefer, median(&lengths))
}

/// The 95 % interval over the periods' own lags, around the lag; none (and a warning)
/// with fewer than [`MIN_PERIODS`].
fn interval(lag: f64, periods: &[PeriodLag], warnings: &mut Vec<String>) -> Option<[f64; 2]> {
    let k = periods.len();
    if k < MIN_PERIODS {
        warnings.push(format!(
            "{k} whole motion periods: an interval needs {MIN_PERIODS} (record longer, ~10 periods)"
        ));
        return None;
    }
    let m = periods.iter().map(|p| p.lag_s).sum::<f64>() / k as f64;
    let sd = (periods.iter().map(|p| (p.lag_s - m).powi(2)).sum::<f64>() / (k - 1) as f64).sqrt();
    let half = t975(k - 1) * sd / (k as f64).sqrt();
    Some([lag - half, lag + half])
}

/// The result's warnings: an ambiguous alias, a lag at the bound, frames without a line
/// or off it (`off`: without, off, of all), a poor agreement.
fn warn(
    warnings: &mut Vec<String>,
    valleys: &[Valley],
    k: usize,
    off: [usize; 3],
    r: f64,
    max: f64,
) {
    let lag = valleys[0].lag_s;
    for v in valleys.iter().skip(1) {
        if k > 0 && 4 * v.periods_preferring >= k {
            warnings.push(format!(
                "ambiguous: {} of {k} motion periods fit better at {:+.1} ms (r = {:+.3}) than at the chosen {:+.1} ms (r = {:+.3}); a motion of varying period and depth tells them apart",
                v.periods_preferring,
                v.lag_s * 1e3,
                v.correlation,
                lag * 1e3,
                r
            ));
        }
    }
    if max - lag.abs() < 2.0 * STEP_S {
        warnings.push(format!(
            "the lag {:+.1} ms is at the search's bound ±{:.0} ms: widen it (--max-lag)",
            lag * 1e3,
            max * 1e3
        ));
    }
    let [without, off_line, total] = off;
    if 10 * (without + off_line) > total.max(1) {
        warnings.push(format!(
            "{without} frames without a line and {off_line} whose line is off the tracked motion, of {total}: check the clip and the reflector's echo"
        ));
    }
    if r.abs() < 0.9 {
        warnings.push(format!(
            "the line follows the tracked motion poorly (r = {r:+.3}): is the probe moving along the beam over a flat reflector?"
        ));
    }
}

/// Where the search settles from a first choice of each frame's line.
struct Settled {
    choice: Vec<Option<usize>>,
    lag: f64,
    cost: f64,
    profile: Vec<(f64, f64)>,
}

/// Searches the lag with the lines chosen, re-chooses each frame's line as the one the
/// fit predicts (none beyond the gate), and again, until the choice holds (4 rounds at
/// most).
fn settle(
    video: &VideoLines,
    used: &[usize],
    mut choice: Vec<Option<usize>>,
    motion: &Motion<'_>,
    max: f64,
) -> Settled {
    let n = (2.0 * max / STEP_S).round() as usize;
    let grid = |k: usize| -max + 2.0 * max * k as f64 / n as f64;
    let mut lag = 0.0;
    let mut profile = Vec::new();
    for _round in 0..4 {
        let (rows, ts) = chosen(video, used, &choice);
        profile = (0..=n)
            .map(|k| (grid(k), fit(&rows, &ts, motion, grid(k)).0))
            .collect();
        let best = profile
            .iter()
            .enumerate()
            .min_by(|a, b| (1.0 - a.1 .1 * a.1 .1).total_cmp(&(1.0 - b.1 .1 * b.1 .1)))
            .map_or(0, |b| b.0);
        lag = minimise(
            |l| cost(&rows, &ts, motion, l),
            grid(best.saturating_sub(1)),
            grid((best + 1).min(n)),
        );
        let (_, a, b) = fit(&rows, &ts, motion, lag);
        let resid: Vec<f64> = rows
            .iter()
            .zip(&ts)
            .map(|(y, t)| y - a - b * motion.at(t - lag))
            .collect();
        let gate = (GATE_SIGMAS * robust_sd(&resid)).max(GATE_MIN_PX);
        let next: Vec<Option<usize>> = used
            .iter()
            .map(|&i| {
                let f = &video.frames[i];
                let pred = a + b * motion.at(f.timestamp_s - lag);
                f.lines
                    .iter()
                    .enumerate()
                    .map(|(k, l)| (k, (l.y_middle - pred).abs()))
                    .filter(|&(_, d)| d <= gate)
                    .min_by(|x, y| x.1.total_cmp(&y.1))
                    .map(|(k, _)| k)
            })
            .collect();
        if next == choice {
            break;
        }
        choice = next;
    }
    let (rows, ts) = chosen(video, used, &choice);
    let cost = if rows.len() >= 2 {
        cost(&rows, &ts, motion, lag)
    } else {
        1.0
    };
    Settled {
        choice,
        lag,
        cost,
        profile,
    }
}

/// The chosen line's row and the frame's timestamp, for each frame with a choice.
fn chosen(video: &VideoLines, used: &[usize], choice: &[Option<usize>]) -> (Vec<f64>, Vec<f64>) {
    used.iter()
        .zip(choice)
        .filter_map(|(&i, c)| {
            let f = &video.frames[i];
            Some((f.lines[(*c)?].y_middle, f.timestamp_s))
        })
        .unzip()
}

#[cfg(test)]
#[path = "align_tests.rs"]
mod tests;
