//! Each frame's breath and phase (dataset.json `breathing.phase`; docs/model.md, "The
//! breath"), and the phases' frames: which frame of each curve stands for phase `k` of
//! breath `c`.
//!
//! - `index` (the paper's rule): breath = frame div `frames_per_cycle`, phase = frame mod it.
//! - `motion`: the breath is read from the recording. The balls ride on the breast, so the
//!   rotation that carries their known breast-frame positions onto where the frame's chain
//!   puts them in the bracket frame is the breast's breathing rotation at that frame
//!   (whether the robot sweeps the probe or holds it still: the chain takes the probe's
//!   motion out). Its component along the breath's principal axis is the signal.
//! - `signal`: breathing.csv's value, interpolated at each frame's timestamp.
//!
//! A signal is cut into breaths at a fixed breath point: half-way up each breath's rise,
//! between that breath's own trough and peak (a crossing is steep, where a trough or peak
//! is flat and wanders in time; taking each breath's own levels keeps the point where it
//! is when the breath is shallower or the baseline drifts). A breath runs from one such
//! point to the next. Phase `k` of a breath that starts at `s` and lasts `d` is the breath
//! state at `s + k·d/frames_per_cycle`; each curve's frame nearest that instant (within one
//! frame interval) stands for it, so a short breath may lend one frame to two neighbouring
//! phases and a long one leaves frames between them unused. Frames before the first whole
//! breath and after the last have no phase (counted, and said). Breath `c` of curve C1 is
//! paired with breath `c` of curve C2.

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

use super::frames::FrameMarkers;
use crate::geometry::{bracket_point, rotation_vector};
use crate::recording::{Dataset, PhaseRule};

/// One breath of one curve: from one breath point to the next.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Breath {
    /// The breath point it starts at, s (the frames' clock).
    pub start_s: f64,
    pub duration_s: f64,
}

/// Where one frame lies in the breathing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FramePhase {
    pub sequence: u8,
    pub frame: u32,
    /// Its breath (0 = the curve's first whole breath); `None`: in no whole breath.
    pub breath: Option<u32>,
    /// Its position in that breath, in phases: `[0, frames_per_cycle)`.
    pub phase: Option<f64>,
}

/// The breaths of both curves and the frames that stand for each phase.
#[derive(Debug, Clone)]
pub struct Phasing {
    /// `breathing.phase`: "index", "motion" or "signal".
    pub rule: &'static str,
    /// `[C1, C2]`.
    pub breaths: [Vec<Breath>; 2],
    /// One per calibration frame, in its order.
    pub frames: Vec<FramePhase>,
    /// (breath, phase, the index of each curve's frame for it), sorted.
    pub groups: Vec<(u32, u32, [Option<usize>; 2])>,
    /// Per curve, frames that lie in no whole breath.
    pub unphased: [usize; 2],
    pub warnings: Vec<String>,
}

/// The phasing of a calibration's frames by the dataset's `breathing.phase`.
pub fn phasing(ds: &Dataset, frames: &[FrameMarkers]) -> Phasing {
    match &ds.meta.breathing {
        PhaseRule::Index => by_index(ds, frames),
        PhaseRule::Motion => by_signal(ds, frames, "motion", &motion_signal(ds, frames)),
        PhaseRule::Signal { samples, .. } => {
            let values = frames
                .iter()
                .enumerate()
                .map(|(i, _)| interpolate(samples, timestamp(ds, i)))
                .collect::<Vec<_>>();
            by_signal(ds, frames, "signal", &values)
        }
    }
}

/// The breaths the markers' motion shows, per curve, whatever rule phases the frames
/// (the verdict compares them with `frames_per_cycle`).
pub fn motion_breaths(ds: &Dataset, frames: &[FrameMarkers]) -> [Vec<Breath>; 2] {
    let values = motion_signal(ds, frames);
    std::array::from_fn(|k| {
        let (t, v) = curve_series(ds, frames, &values, k as u8 + 1);
        breaths_of(&breath_points(&t, &v, ds.meta.fps, nominal_s(ds)))
    })
}

/// The breath `frames_per_cycle` stands for, s.
fn nominal_s(ds: &Dataset) -> f64 {
    ds.meta.frames_per_cycle as f64 / ds.meta.fps
}

/// Frame `i`'s timestamp, NaN when the dataset does not hold it.
fn timestamp(ds: &Dataset, i: usize) -> f64 {
    ds.frames.get(i).map_or(f64::NAN, |f| f.timestamp_s)
}

/// The paper's rule: breath = frame div `frames_per_cycle`, phase = frame mod it.
fn by_index(ds: &Dataset, frames: &[FrameMarkers]) -> Phasing {
    let fpc = ds.meta.frames_per_cycle.max(1);
    let mut map: std::collections::BTreeMap<(u32, u32), [Option<usize>; 2]> = Default::default();
    let mut starts: [std::collections::BTreeMap<u32, f64>; 2] = Default::default();
    let mut out = Vec::with_capacity(frames.len());
    for (i, f) in frames.iter().enumerate() {
        let (c, p) = (f.frame / fpc, f.frame % fpc);
        map.entry((c, p)).or_default()[f.sequence as usize - 1] = Some(i);
        // A frame's time when the dataset holds it (the live engine's history does not).
        let start = timestamp(ds, i) - p as f64 / ds.meta.fps;
        if start.is_finite() {
            starts[f.sequence as usize - 1].entry(c).or_insert(start);
        }
        out.push(FramePhase {
            sequence: f.sequence,
            frame: f.frame,
            breath: Some(c),
            phase: Some(p as f64),
        });
    }
    let duration_s = fpc as f64 / ds.meta.fps;
    Phasing {
        rule: "index",
        breaths: starts.map(|s| {
            s.values()
                .map(|&start_s| Breath {
                    start_s,
                    duration_s,
                })
                .collect()
        }),
        frames: out,
        groups: map.into_iter().map(|((c, p), f)| (c, p, f)).collect(),
        unphased: [0, 0],
        warnings: Vec::new(),
    }
}

/// Phases from a breathing value per frame (`None` where a frame has none).
fn by_signal(
    ds: &Dataset,
    frames: &[FrameMarkers],
    rule: &'static str,
    values: &[Option<f64>],
) -> Phasing {
    let fpc = ds.meta.frames_per_cycle.max(1);
    let interval = 1.0 / ds.meta.fps;
    let mut out: Vec<FramePhase> = frames
        .iter()
        .map(|f| FramePhase {
            sequence: f.sequence,
            frame: f.frame,
            breath: None,
            phase: None,
        })
        .collect();
    let mut map: std::collections::BTreeMap<(u32, u32), [Option<usize>; 2]> = Default::default();
    let mut breaths: [Vec<Breath>; 2] = Default::default();
    let mut unphased = [0usize; 2];
    let mut warnings = Vec::new();
    for seq in 1..=2u8 {
        let k = seq as usize - 1;
        // This curve's frames in time order.
        let mut order: Vec<(f64, usize)> = (0..frames.len())
            .filter(|&i| frames[i].sequence == seq)
            .map(|i| (timestamp(ds, i), i))
            .filter(|(t, _)| t.is_finite())
            .collect();
        order.sort_by(|a, b| a.0.total_cmp(&b.0));
        if order.is_empty() {
            continue;
        }
        let (t, v) = curve_series(ds, frames, values, seq);
        let list = breaths_of(&breath_points(&t, &v, ds.meta.fps, nominal_s(ds)));
        breaths[k] = list.clone();
        for (b, breath) in list.iter().enumerate() {
            for p in 0..fpc {
                let at = breath.start_s + p as f64 * breath.duration_s / fpc as f64;
                if let Some(i) = nearest(&order, at, interval) {
                    map.entry((b as u32, p)).or_default()[k] = Some(i);
                }
            }
        }
        for &(t, i) in &order {
            let Some(b) = list
                .iter()
                .position(|br| t >= br.start_s && t < br.start_s + br.duration_s)
            else {
                unphased[k] += 1;
                continue;
            };
            let br = list[b];
            out[i].breath = Some(b as u32);
            out[i].phase = Some(((t - br.start_s) / br.duration_s * fpc as f64).min(fpc as f64));
        }
        let source = if rule == "motion" {
            "the markers' motion"
        } else {
            "the breathing signal"
        };
        if list.is_empty() {
            warnings.push(format!(
                "curve C{seq}: no whole breath was found in {source} ({} frames): none of its frames is phased",
                order.len()
            ));
        } else if unphased[k] > 0 {
            warnings.push(format!(
                "curve C{seq}: {} of {} frames lie before its first whole breath or after its last (breaths are cut half-way up each rise) and are not phased",
                unphased[k],
                order.len()
            ));
        }
    }
    Phasing {
        rule,
        breaths,
        frames: out,
        groups: map.into_iter().map(|((c, p), f)| (c, p, f)).collect(),
        unphased,
        warnings,
    }
}

/// The frame of `order` (time, index; sorted) nearest `at`, if within `within` s.
fn nearest(order: &[(f64, usize)], at: f64, within: f64) -> Option<usize> {
    let j = order.partition_point(|x| x.0 < at);
    [j.checked_sub(1), Some(j)]
        .into_iter()
        .flatten()
        .filter_map(|j| order.get(j))
        .min_by(|a, b| (a.0 - at).abs().total_cmp(&(b.0 - at).abs()))
        .filter(|x| (x.0 - at).abs() <= within)
        .map(|x| x.1)
}

/// One curve's (time, value) in time order, frames without a value left out.
fn curve_series(
    ds: &Dataset,
    frames: &[FrameMarkers],
    values: &[Option<f64>],
    seq: u8,
) -> (Vec<f64>, Vec<f64>) {
    let mut pts: Vec<(f64, f64)> = (0..frames.len())
        .filter(|&i| frames[i].sequence == seq)
        .filter_map(|i| Some((timestamp(ds, i), values.get(i).copied().flatten()?)))
        .filter(|(t, v)| t.is_finite() && v.is_finite())
        .collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    pts.into_iter().unzip()
}

/// A breathing signal's value at `t`: linear between the samples around it; `None` outside.
fn interpolate(samples: &[[f64; 2]], t: f64) -> Option<f64> {
    let j = samples.partition_point(|s| s[0] < t);
    if j < samples.len() && samples[j][0] == t {
        return Some(samples[j][1]);
    }
    let (a, b) = (samples.get(j.checked_sub(1)?)?, samples.get(j)?);
    Some(a[1] + (b[1] - a[1]) * (t - a[0]) / (b[0] - a[0]))
}

/// At least this many of a frame's balls for its breathing rotation.
const MIN_BALLS: usize = 3;

/// The breathing value of every frame from its markers: the breast's rotation at that
/// frame (the rotation carrying the balls' breast-frame positions, less the bracket →
/// breast translation, onto the bracket-frame points the chain gives them: orthogonal
/// Procrustes about the bracket's origin), as a rotation vector from the curves' mean,
/// along the principal axis of both curves' rotations together (so that the two curves'
/// values mean the same breath state). Its sign makes the breath dwell low: real breaths
/// pause longest at end-exhale, so the rise is the inhale.
fn motion_signal(ds: &Dataset, frames: &[FrameMarkers]) -> Vec<Option<f64>> {
    let g = &ds.meta.image;
    let t0 = Vector3::from(ds.meta.bracket_to_breast_translation_mm);
    let rotations: Vec<Option<Matrix3<f64>>> = frames
        .iter()
        .map(|f| {
            let known = ds.meta.markers(f.sequence);
            let pairs: Vec<(Vector3<f64>, Vector3<f64>)> = f
                .markers
                .iter()
                .zip(known)
                .filter_map(|(m, k)| {
                    m.map(|[u, v]| {
                        (
                            bracket_point(&f.image_to_bracket, g, u, v),
                            Vector3::from(*k) - t0,
                        )
                    })
                })
                .collect();
            (pairs.len() >= MIN_BALLS)
                .then(|| procrustes(&pairs))
                .flatten()
        })
        .collect();
    let Some(reference) = rotations.iter().flatten().next().copied() else {
        return vec![None; frames.len()];
    };
    let rv: Vec<Option<Vector3<f64>>> = rotations
        .iter()
        .map(|r| r.map(|r| rotation_vector(&(r * reference.transpose()))))
        .collect();
    // Each curve about its own mean (a bias between the curves is not the breath).
    let mut centred = rv.clone();
    for seq in 1..=2u8 {
        let of = |i: &usize| frames[*i].sequence == seq && rv[*i].is_some();
        let idx: Vec<usize> = (0..frames.len()).filter(of).collect();
        if idx.is_empty() {
            continue;
        }
        let mean = idx.iter().filter_map(|&i| rv[i]).sum::<Vector3<f64>>() / idx.len() as f64;
        for &i in &idx {
            centred[i] = rv[i].map(|x| x - mean);
        }
    }
    let pts: Vec<Vector3<f64>> = centred.iter().flatten().copied().collect();
    if pts.len() < 2 {
        return vec![None; frames.len()];
    }
    let cov = pts.iter().map(|x| x * x.transpose()).sum::<Matrix3<f64>>() / pts.len() as f64;
    let eig = cov.symmetric_eigen();
    let k = eig.eigenvalues.imax();
    let axis: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
    let mut values: Vec<Option<f64>> = centred.iter().map(|x| x.map(|x| x.dot(&axis))).collect();
    // Skewness: a long low dwell and a short high peak is positive.
    let s: Vec<f64> = values.iter().flatten().copied().collect();
    let n = s.len() as f64;
    let mean = s.iter().sum::<f64>() / n;
    let m3 = s.iter().map(|x| (x - mean).powi(3)).sum::<f64>() / n;
    if m3 < 0.0 {
        for v in values.iter_mut().flatten() {
            *v = -*v;
        }
    }
    values
}

/// The rotation `R` minimising `Σ |R p − q|²` over the pairs `(p, q)`; `None` when the
/// points do not fix one (collinear with the origin, or degenerate).
fn procrustes(pairs: &[(Vector3<f64>, Vector3<f64>)]) -> Option<Matrix3<f64>> {
    let h: Matrix3<f64> = pairs.iter().map(|(p, q)| q * p.transpose()).sum();
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let s = svd.singular_values;
    if s[1].is_nan() || s[1] <= 1e-9 * s[0].max(1e-300) {
        return None;
    }
    let d = (u * vt).determinant().signum();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * vt;
    r.iter().all(|x| x.is_finite()).then_some(r)
}

/// The longest gap in a signal a breath may span, s: beyond it the signal is cut in two
/// and no breath crosses the gap.
pub const MAX_GAP_S: f64 = 0.5;

/// The breath points of a signal (times sorted, values finite): for every rise from a
/// trough to a peak, the instant it crosses half-way between them; one list per stretch
/// of the signal without a gap longer than [`MAX_GAP_S`]. Rises are told from falls with
/// hysteresis on the signal less its mean over a nominal breath (`nominal_s`, centred): a
/// drifting baseline does not hide them.
pub fn breath_points(t: &[f64], v: &[f64], fps: f64, nominal_s: f64) -> Vec<Vec<f64>> {
    if t.len() < 8 {
        return Vec::new();
    }
    let d = detrended(t, v, nominal_s);
    let mut sorted = d.clone();
    sorted.sort_by(f64::total_cmp);
    let q = |p: f64| sorted[((sorted.len() - 1) as f64 * p).round() as usize];
    let (lo, hi) = (q(0.05), q(0.95));
    let range = hi - lo;
    if range.is_nan() || range <= 0.0 {
        return Vec::new();
    }
    let (low, high) = (lo + 0.3 * range, lo + 0.7 * range);
    let mut points = Vec::new();
    // Each stretch without a gap on its own.
    let mut start = 0;
    for end in 1..=t.len() {
        if end < t.len() && t[end] - t[end - 1] <= MAX_GAP_S {
            continue;
        }
        // Smoothed over about a tenth of a second, centred (shifts nothing in time).
        let h = ((0.05 * fps).round() as usize).max(1);
        let smooth = |raw: &[f64]| -> Vec<f64> {
            (0..raw.len())
                .map(|i| {
                    let (a, b) = (i.saturating_sub(h), (i + h + 1).min(raw.len()));
                    raw[a..b].iter().sum::<f64>() / (b - a) as f64
                })
                .collect()
        };
        points.push(stretch_points(
            &t[start..end],
            &smooth(&v[start..end]),
            &smooth(&d[start..end]),
            low,
            high,
        ));
        start = end;
    }
    points
}

/// `v` less its mean over `[t − w/2, t + w/2]` at every sample.
fn detrended(t: &[f64], v: &[f64], w: f64) -> Vec<f64> {
    if !(w > 0.0 && w.is_finite()) {
        return v.to_vec();
    }
    let mut prefix = vec![0.0; v.len() + 1];
    for (i, x) in v.iter().enumerate() {
        prefix[i + 1] = prefix[i] + x;
    }
    let (mut a, mut b) = (0usize, 0usize);
    (0..v.len())
        .map(|i| {
            while t[a] < t[i] - w / 2.0 {
                a += 1;
            }
            while b < v.len() && t[b] <= t[i] + w / 2.0 {
                b += 1;
            }
            v[i] - (prefix[b] - prefix[a]) / (b - a).max(1) as f64
        })
        .collect()
}

/// [`breath_points`] of one stretch without gaps: rises and falls told on the detrended
/// `d` (thresholds `low`, `high`), each rise's trough, peak and crossing on the signal `s`.
fn stretch_points(t: &[f64], s: &[f64], d: &[f64], low: f64, high: f64) -> Vec<f64> {
    // Rises and falls with hysteresis: (index it went above `high`, index it went below `low`).
    #[derive(PartialEq)]
    enum State {
        Unknown,
        Low,
        High,
    }
    let mut state = State::Unknown;
    let mut ups: Vec<usize> = Vec::new();
    let mut downs: Vec<usize> = Vec::new();
    for (i, &x) in d.iter().enumerate() {
        if x < low && state != State::Low {
            if state == State::High {
                downs.push(i);
            }
            state = State::Low;
        } else if x > high && state != State::High {
            if state == State::Low {
                ups.push(i);
            }
            state = State::High;
        }
    }
    let mut out = Vec::new();
    for &u in &ups {
        // The fall before this rise (or the stretch's start) and the fall after it: a rise
        // not followed by a fall has not shown its peak.
        let before = downs.iter().rev().find(|&&d| d < u).copied().unwrap_or(0);
        let Some(&after) = downs.iter().find(|&&d| d > u) else {
            continue;
        };
        let trough = (before..=u).min_by(|&a, &b| s[a].total_cmp(&s[b]));
        let peak = (u..=after).max_by(|&a, &b| s[a].total_cmp(&s[b]));
        let (Some(trough), Some(peak)) = (trough, peak) else {
            continue;
        };
        let level = 0.5 * (s[trough] + s[peak]);
        if let Some(j) = (trough..peak).find(|&j| s[j] < level && s[j + 1] >= level) {
            let f = (level - s[j]) / (s[j + 1] - s[j]);
            out.push(t[j] + f * (t[j + 1] - t[j]));
        }
    }
    out
}

/// Breaths between consecutive breath points of each stretch (none spans a gap).
fn breaths_of(stretches: &[Vec<f64>]) -> Vec<Breath> {
    stretches
        .iter()
        .flat_map(|points| points.windows(2))
        .map(|w| Breath {
            start_s: w[0],
            duration_s: w[1] - w[0],
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Breaths of 2.4–3.9 s and 85–115 % amplitude, sampled at 30 Hz with noise: each
    /// breath point lands where the breath's own rise crosses half-way (`sin⁴(πφ) = ½`,
    /// φ = 0.3183 of that breath) within 0.15 of a frame (the smoothing's ~3 ms, the same
    /// for every breath). On a baseline drifting by a twentieth of the amplitude a second,
    /// within half a frame, and every breath's point off by the same within a fifth of a
    /// frame: what pairs phases is where each breath is cut, alike.
    #[test]
    fn breath_points_are_half_way_up_each_rise() {
        let durations = [3.0, 2.4, 3.9, 3.3, 2.7];
        let amplitudes = [1.0, 0.85, 1.15, 0.9, 1.1];
        let mut starts = vec![0.2];
        for d in durations {
            starts.push(starts.last().unwrap() + d);
        }
        let fps = 30.0;
        let phi = (0.5f64.powf(0.25)).asin() / std::f64::consts::PI;
        for (drift, within, spread) in [(0.0, 0.15, 0.15), (0.05, 0.5, 0.2)] {
            let mut rng = crate::rng::SplitMix64::derive(1, 2);
            let (mut t, mut v) = (Vec::new(), Vec::new());
            let mut x = 0.0;
            while x < *starts.last().unwrap() {
                let k = starts[1..].partition_point(|&e| e <= x);
                let w = if k < durations.len() {
                    let phi = (x - starts[k]) / durations[k];
                    amplitudes[k] * (std::f64::consts::PI * phi).sin().powi(4)
                } else {
                    0.0
                };
                t.push(x);
                v.push(w + drift * x + 0.003 * rng.normal());
                x += 1.0 / fps;
            }
            let points = breath_points(&t, &v, fps, 3.0);
            assert_eq!(points.len(), 1);
            assert_eq!(points[0].len(), durations.len(), "{points:?}");
            let off: Vec<f64> = points[0]
                .iter()
                .enumerate()
                .map(|(k, p)| (p - (starts[k] + phi * durations[k])) * fps)
                .collect();
            let (lo, hi) = off
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                    (a.min(x), b.max(x))
                });
            assert!(
                lo > -within && hi < within && hi - lo < spread,
                "drift {drift}: off by {off:?} frames"
            );
            assert_eq!(breaths_of(&points).len(), durations.len() - 1);
        }
    }

    /// A gap longer than [`MAX_GAP_S`] parts the signal: no breath spans it.
    #[test]
    fn no_breath_spans_a_gap() {
        let (mut t, mut v) = (Vec::new(), Vec::new());
        for i in 0..900 {
            let x = i as f64 / 30.0;
            if (12.0..13.0).contains(&x) {
                continue;
            }
            t.push(x);
            v.push((std::f64::consts::PI * x / 3.0).sin().powi(4));
        }
        let stretches = breath_points(&t, &v, 30.0, 3.0);
        assert_eq!(stretches.len(), 2);
        for b in breaths_of(&stretches) {
            assert!(b.duration_s < 3.1 && b.duration_s > 2.9, "{b:?}");
        }
    }

    #[test]
    fn procrustes_recovers_a_rotation() {
        let r = nalgebra::Rotation3::from_euler_angles(0.1, -0.2, 0.3);
        let pts = [
            Vector3::new(80.0, 0.0, 40.0),
            Vector3::new(60.0, 0.0, 20.0),
            Vector3::new(0.0, 70.0, 30.0),
        ];
        let pairs: Vec<_> = pts.iter().map(|p| (*p, r * p)).collect();
        let got = procrustes(&pairs).expect("rotation");
        assert!((got - r.matrix()).norm() < 1e-12);
        // Collinear with the origin: no rotation fixed.
        let line: Vec<_> = (1..4)
            .map(|k| {
                (
                    Vector3::new(k as f64, 0.0, 0.0),
                    Vector3::new(k as f64, 0.0, 0.0),
                )
            })
            .collect();
        assert!(procrustes(&line).is_none());
    }
}
