//! Whether a calibration is usable: a status (`ok`, `check`, `fail`), the reasons, and
//! hints for the usual mistakes (docs/formats.md, "The verdict"). Judged from the
//! calibration and its recording only — never from a simulation's truth.

use nalgebra::Vector3;
use serde::Serialize;

use super::breathing::motion_breaths;
use super::Calibration;
use crate::detect::markers::Detection;
use crate::recording::{Dataset, PhaseRule};

/// How usable a calibration is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    /// Nothing found against it.
    Ok,
    /// Usable only once the reasons are understood.
    Check,
    /// Not usable: `calibrate` exits 3.
    Fail,
}

impl Status {
    pub fn name(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::Check => "check",
            Status::Fail => "fail",
        }
    }
}

/// The verdict: its status, every reason for it, and what to look at.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    pub status: Status,
    pub reasons: Vec<String>,
    pub hints: Vec<String>,
}

impl Verdict {
    /// Before judging: `ok` with nothing said (replaced by [`verdict`]).
    pub fn unjudged() -> Self {
        Verdict {
            status: Status::Ok,
            reasons: Vec::new(),
            hints: Vec::new(),
        }
    }
}

/// CR or TRE (mm, cross-cycle when the recording has two cycles, else leave-one-phase-out)
/// above this makes a calibration `check`…
pub const ACCURACY_CHECK_MM: f64 = 1.0;
/// …and above this `fail`: a needle placed by it could miss a 5 mm lesion.
pub const ACCURACY_FAIL_MM: f64 = 2.0;
/// Phases solved: below this share `check`, below [`SOLVED_FAIL`] `fail`.
pub const SOLVED_CHECK: f64 = 0.95;
pub const SOLVED_FAIL: f64 = 0.5;
/// Frames with every marker found: below this share `check`.
pub const FOUND_CHECK: f64 = 0.9;
/// Detected ball spacings off `markers_mm` by more than this share: a scale error.
pub const SPACING_SCALE_CHECK: f64 = 0.02;
/// One marker whose spacings to the others are off by more than this (mm, median over
/// frames) while the others agree: that marker is not where dataset.json says.
pub const MARKER_OFF_CHECK_MM: f64 = 0.5;
/// …consistently: the frames' spacing errors of that marker scatter by at most this (mm,
/// median absolute deviation).
pub const MARKER_OFF_SCATTER_MM: f64 = 0.2;
/// Under `index`, a breath (found in the markers' motion) further than this share from
/// `frames_per_cycle`: the breaths are not what the phases assume.
pub const BREATH_MISMATCH: f64 = 0.1;
/// Under `motion` or `signal`, a breath shorter or longer than these shares of the
/// curve's median breath is said.
pub const BREATH_ODD: (f64, f64) = (0.6, 1.6);
/// Frames left out for want of a tracker pose: above this share `check`.
pub const LEFT_OUT_CHECK: f64 = 0.05;

struct Findings {
    status: Status,
    reasons: Vec<String>,
    hints: Vec<String>,
}

impl Findings {
    fn add(&mut self, status: Status, reason: String, hint: Option<String>) {
        self.status = self.status.max(status);
        if !self.reasons.contains(&reason) {
            self.reasons.push(reason);
        }
        if let Some(h) = hint {
            if !self.hints.contains(&h) {
                self.hints.push(h);
            }
        }
    }
}

/// The verdict on `cal`, a calibration of `ds`; with the detector's raw `detections` (per
/// frame, strongest first), frames whose balls could not be matched to `markers_mm` still
/// tell which marker's position does not fit.
pub fn verdict(ds: &Dataset, cal: &Calibration, detections: Option<&[Vec<Detection>]>) -> Verdict {
    let mut v = Findings {
        status: Status::Ok,
        reasons: Vec::new(),
        hints: Vec::new(),
    };
    curves(ds, cal, &mut v);
    solved(cal, &mut v);
    accuracy(cal, &mut v);
    spacing(ds, cal, detections, &mut v);
    breath(ds, cal, &mut v);
    warnings(ds, cal, &mut v);
    Verdict {
        status: v.status,
        reasons: v.reasons,
        hints: v.hints,
    }
}

/// A curve with no frames; markers missing, and on which curve.
fn curves(ds: &Dataset, cal: &Calibration, v: &mut Findings) {
    let mut short_share = [0.0; 2];
    for seq in 1..=2u8 {
        let frames: Vec<_> = cal.frames.iter().filter(|f| f.sequence == seq).collect();
        if frames.is_empty() {
            v.add(
                Status::Fail,
                format!("curve C{seq} has no frames: the method pairs a frame of each curve"),
                Some(format!(
                    "give curve {seq}'s recording (dataset.json `recordings`) or its frames (sequence {seq} in frames.csv)"
                )),
            );
            continue;
        }
        let short = frames
            .iter()
            .filter(|f| f.found() < f.markers.len())
            .count();
        short_share[seq as usize - 1] = short as f64 / frames.len() as f64;
    }
    let total = cal.frames.len().max(1);
    let short = cal.frames_short().count();
    let found = 1.0 - short as f64 / total as f64;
    if found < FOUND_CHECK && !cal.frames.is_empty() {
        let [a, b] = short_share;
        let hint = if (a - b).abs() >= 0.3 {
            let (worse, better) = if a > b { (1, 2) } else { (2, 1) };
            format!(
                "the missing markers are on curve C{worse} ({:.0} % of its frames, C{better} {:.0} %): look at C{worse}'s frames — a ball out of the image, under the skin line, or off its plane; its markers_mm.c{worse}",
                100.0 * short_share[worse - 1],
                100.0 * short_share[better - 1]
            )
        } else {
            format!(
                "markers are missing on both curves ({:.0} % and {:.0} % of their frames): when the balls look larger or smaller than ball_radius_mm ({} mm) at the pixel spacing ({:.4} × {:.4} mm), the detector passes them over — check ball_radius_mm and image.mm_per_px / image_to_probe",
                100.0 * a,
                100.0 * b,
                ds.meta.ball_radius_mm,
                ds.meta.image.mm_per_px[0],
                ds.meta.image.mm_per_px[1]
            )
        };
        v.add(
            Status::Check,
            format!(
                "{short} of {} frames ({:.0} %) miss markers",
                cal.frames.len(),
                100.0 * (1.0 - found)
            ),
            Some(hint),
        );
    }
}

fn solved(cal: &Calibration, v: &mut Findings) {
    let n = cal.phases.len();
    if n == 0 {
        return;
    }
    let solved = cal.phases.iter().filter(|p| p.solution.is_some()).count();
    let share = solved as f64 / n as f64;
    let status = if share < SOLVED_FAIL {
        Status::Fail
    } else if share < SOLVED_CHECK {
        Status::Check
    } else {
        return;
    };
    v.add(
        status,
        format!("{solved} of {n} phases solved ({:.0} %)", 100.0 * share),
        None,
    );
}

fn accuracy(cal: &Calibration, v: &mut Findings) {
    let (which, e) = match (
        &cal.evaluation.cross_cycle,
        &cal.evaluation.leave_one_phase_out,
    ) {
        (Some(c), _) => ("cross-cycle", c),
        (None, Some(l)) => ("leave-one-phase-out", l),
        (None, None) => return,
    };
    for (name, x) in [("CR", e.cr_mm), ("TRE", e.tre_mm)] {
        let status = if !x.is_finite() || x > ACCURACY_FAIL_MM {
            Status::Fail
        } else if x > ACCURACY_CHECK_MM {
            Status::Check
        } else {
            continue;
        };
        v.add(
            status,
            format!(
                "{which} {name} is {x:.3} mm (check above {ACCURACY_CHECK_MM} mm, fail above {ACCURACY_FAIL_MM} mm)"
            ),
            None,
        );
    }
}

/// A frame's `k` strongest detections ordered along its curve: by their projection on the
/// detections' main direction, in the sense whose spacings fit `nominal` best.
fn ordered_candidates(
    lin: &nalgebra::Matrix3<f64>,
    dets: &[Detection],
    nominal: &[[f64; 3]],
) -> Option<Vec<Option<[f64; 2]>>> {
    let k = nominal.len();
    if dets.len() < k || k < 2 {
        return None;
    }
    let pts: Vec<Vector3<f64>> = dets[..k]
        .iter()
        .map(|d| lin * Vector3::new(d.u, d.v, 0.0))
        .collect();
    let mean = pts.iter().sum::<Vector3<f64>>() / k as f64;
    let mut cov = nalgebra::Matrix3::zeros();
    for p in &pts {
        let d = p - mean;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let (axis, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))?;
    let dir = eig.eigenvectors.column(axis).into_owned();
    let mut order: Vec<usize> = (0..k).collect();
    order.sort_by(|&a, &b| {
        (pts[a] - mean)
            .dot(&dir)
            .total_cmp(&(pts[b] - mean).dot(&dir))
    });
    let misfit = |o: &[usize]| -> f64 {
        let mut e = 0.0;
        for i in 0..k {
            for j in i + 1..k {
                let d = (pts[o[i]] - pts[o[j]]).norm();
                let n = (Vector3::from(nominal[i]) - Vector3::from(nominal[j])).norm();
                e += (d - n).abs();
            }
        }
        e
    };
    let reversed: Vec<usize> = order.iter().rev().copied().collect();
    if misfit(&reversed) < misfit(&order) {
        order = reversed;
    }
    Some(
        order
            .iter()
            .map(|&i| Some([dets[i].u, dets[i].v]))
            .collect(),
    )
}

/// Detected ball spacings against `markers_mm`: a scale error, or one marker off.
fn spacing(
    ds: &Dataset,
    cal: &Calibration,
    detections: Option<&[Vec<Detection>]>,
    v: &mut Findings,
) {
    let m = ds.meta.image.image_to_probe();
    let lin = m.fixed_view::<3, 3>(0, 0).into_owned();
    let mut all_ratios = Vec::new();
    for seq in 1..=2u8 {
        let nominal = ds.meta.markers(seq);
        let k = nominal.len();
        if k < 2 {
            continue;
        }
        // Each frame's markers: as identified, or (identities not found) the strongest
        // detections in their order along the curve.
        let sets: Vec<Vec<Option<[f64; 2]>>> = cal
            .frames
            .iter()
            .enumerate()
            .filter(|(_, f)| f.sequence == seq)
            .filter_map(|(i, f)| {
                if f.found() == k {
                    Some(f.markers.clone())
                } else {
                    detections
                        .and_then(|d| d.get(i))
                        .and_then(|d| ordered_candidates(&lin, d, nominal))
                }
            })
            .collect();
        // Per pair: the detected distance (mm, in the image plane) over the nominal one.
        let mut pair: Vec<Vec<(f64, f64)>> = vec![Vec::new(); k * k];
        for markers in &sets {
            for i in 0..k {
                for j in i + 1..k {
                    let (Some(a), Some(b)) = (markers[i], markers[j]) else {
                        continue;
                    };
                    let d = (lin * Vector3::new(a[0] - b[0], a[1] - b[1], 0.0)).norm();
                    let n = (Vector3::from(nominal[i]) - Vector3::from(nominal[j])).norm();
                    if n > 0.0 {
                        pair[i * k + j].push((d, n));
                    }
                }
            }
        }
        let ratios: Vec<f64> = pair.iter().flatten().map(|(d, n)| d / n).collect();
        if ratios.len() < 8 {
            continue;
        }
        all_ratios.extend(&ratios);
        let scale = median(ratios);
        // After the common scale, each marker's spacing error to the others, frame by frame
        // (mean over its pairs), then its median over frames and how much that scatters.
        let per_frame: Vec<Vec<f64>> = (0..k)
            .map(|i| {
                sets.iter()
                    .filter_map(|markers| {
                        let a = markers[i]?;
                        let mut sum = 0.0;
                        for j in (0..k).filter(|&j| j != i) {
                            let b = markers[j]?;
                            let d = (lin * Vector3::new(a[0] - b[0], a[1] - b[1], 0.0)).norm();
                            let n = (Vector3::from(nominal[i]) - Vector3::from(nominal[j])).norm();
                            sum += (d / scale - n).abs();
                        }
                        Some(sum / (k - 1) as f64)
                    })
                    .collect()
            })
            .collect();
        let off: Vec<f64> = per_frame.iter().map(|d| median(d.clone())).collect();
        let scatter: Vec<f64> = per_frame
            .iter()
            .zip(&off)
            .map(|(d, m)| median(d.iter().map(|x| (x - m).abs()).collect()))
            .collect();
        if k >= 3 {
            let (worst, &w) = off
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .unwrap_or((0, &0.0));
            let others = off
                .iter()
                .enumerate()
                .filter(|(i, _)| *i != worst)
                .map(|(_, x)| *x)
                .fold(0.0f64, f64::max);
            // A marker moved moves its spacings to every other, the same in every frame; the
            // others' spacings to each other stay. (A ball hidden, its place taken by a
            // different speckle blob each frame, scatters by millimetres: not a marker off.)
            if w > MARKER_OFF_CHECK_MM
                && others < 0.75 * w
                && scatter[worst] <= MARKER_OFF_SCATTER_MM
            {
                v.add(
                    Status::Check,
                    format!(
                        "marker {} of curve C{seq} is detected {w:.2} mm (median) off the spacings markers_mm.c{seq} gives it to the others",
                        worst + 1
                    ),
                    Some(format!(
                        "measure marker {} of curve C{seq} again (markers_mm.c{seq}[{}]): a ball moved on the skin, or a typing error",
                        worst + 1,
                        worst
                    )),
                );
            }
        }
    }
    if all_ratios.len() >= 8 {
        let scale = median(all_ratios);
        if (scale - 1.0).abs() > SPACING_SCALE_CHECK {
            v.add(
                Status::Check,
                format!(
                    "the detected balls are {:.1} % {} apart than markers_mm says",
                    100.0 * (scale - 1.0).abs(),
                    if scale > 1.0 { "further" } else { "closer" }
                ),
                Some(format!(
                    "check image.mm_per_px / image_to_probe (the pixel spacing): a spacing {:.1} % too {} gives this",
                    100.0 * (scale - 1.0).abs(),
                    if scale > 1.0 { "large" } else { "small" }
                )),
            );
        }
    }
}

/// The breaths against what the phases assume. Under `index` (phase = frame mod
/// `frames_per_cycle`) the breaths the markers' motion shows ([`motion_breaths`]) must each
/// last `frames_per_cycle` frames; under `motion` or `signal` each breath is phased on its
/// own, and one far off the others (a sigh, a cough, a breath held, or two breaths the
/// segmentation could not part) is said.
fn breath(ds: &Dataset, cal: &Calibration, v: &mut Findings) {
    let fpc = ds.meta.frames_per_cycle as f64;
    if fpc < 4.0 {
        return;
    }
    let fps = ds.meta.fps;
    let index = matches!(ds.meta.breathing, PhaseRule::Index);
    let signal = matches!(ds.meta.breathing, PhaseRule::Signal { .. });
    let found = if index {
        motion_breaths(ds, &cal.frames)
    } else {
        cal.phasing.breaths.clone()
    };
    for (k, breaths) in found.iter().enumerate() {
        let seq = k + 1;
        if breaths.is_empty() {
            if !index && cal.frames.iter().any(|f| f.sequence as usize == seq) {
                v.add(
                    Status::Check,
                    format!(
                        "curve C{seq} shows no whole breath in its {}: none of its frames is used, every phase rests on the other curve",
                        if signal { "breathing signal" } else { "markers' motion" }
                    ),
                    Some(format!(
                        "check curve C{seq}'s {}: at least two rises, no gap over {} s",
                        if signal { "breathing.csv times against its frames' timestamps" } else { "markers' detection (they must be found in most frames)" },
                        super::breathing::MAX_GAP_S
                    )),
                );
            }
            continue;
        }
        let frames: Vec<f64> = breaths.iter().map(|b| b.duration_s * fps).collect();
        let typical = median(frames.clone());
        let (short, long) = frames
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(a, b), &d| (a.min(d), b.max(d)));
        if index {
            if (typical / fpc - 1.0).abs() > BREATH_MISMATCH {
                v.add(
                    Status::Check,
                    format!(
                        "curve C{seq}'s breaths last a median {typical:.0} frames ({:.2} s), not the frames_per_cycle = {fpc} frames each breath is assumed to last",
                        typical / fps
                    ),
                    Some(format!(
                        "set frames_per_cycle to the breath's length in frames (about {typical:.0} here), or breathing.phase to \"motion\": phase = frame mod frames_per_cycle pairs frames of the same breath state only when every breath lasts that long"
                    )),
                );
            } else if frames
                .iter()
                .any(|d| (d / fpc - 1.0).abs() > BREATH_MISMATCH)
            {
                v.add(
                    Status::Check,
                    format!(
                        "curve C{seq}'s breaths last {short:.0} to {long:.0} frames, not each the frames_per_cycle = {fpc} frames that phase = frame mod frames_per_cycle assumes"
                    ),
                    Some(
                        "set breathing.phase to \"motion\" (or \"signal\" with a breathing belt's recording): each breath is then phased on its own".into(),
                    ),
                );
            }
        } else if let Some((b, d)) = frames
            .iter()
            .enumerate()
            .find(|(_, &d)| d < BREATH_ODD.0 * typical || d > BREATH_ODD.1 * typical)
        {
            v.add(
                Status::Check,
                format!(
                    "curve C{seq}'s breath {b} lasts {:.2} s against a median of {:.2} s",
                    d / fps,
                    typical / fps
                ),
                Some(format!(
                    "look at curve C{seq}'s breath {b} (the result's breathing.breaths): a sigh, a cough or a held breath pairs poorly with the other curve's breath {b}"
                )),
            );
        }
    }
}

/// What the recording and the calibration warned about that bears on the result.
fn warnings(ds: &Dataset, cal: &Calibration, v: &mut Findings) {
    for w in ds
        .warnings
        .iter()
        .filter(|w| w.contains(crate::io::dataset::UNKNOWN_KEY))
    {
        v.add(
            Status::Check,
            "dataset.json has a key sonocal does not know (ignored)".into(),
            Some(w.clone()),
        );
    }
    let n = ds.frames_left_out;
    let total = (cal.frames.len() + n).max(1);
    if n as f64 / total as f64 > LEFT_OUT_CHECK {
        v.add(
            Status::Check,
            format!("{n} of {total} frames were left out: no tracker pose at their time"),
            Some(
                "the tracker started late or stopped early, or the clocks disagree: check the timestamps, and tracker_lag_s".into(),
            ),
        );
    }
    for w in &cal.warnings {
        if w.contains("residual is") || w.contains("follows the breathing") {
            v.add(
                Status::Check,
                "a marker's residuals show structure the model does not explain".into(),
                Some(w.clone()),
            );
        }
    }
    if let Some(e) = &cal.estimated {
        lag(e, v);
    }
}

/// What the lag's estimate says about the clock: an alias the wide scan found (one kept,
/// or none near the given lag), or a fit that ran to its search bound.
fn lag(e: &crate::calibrate::estimate::Estimated, v: &mut Findings) {
    const MEASURE: &str =
        "measure the lag (`sonocal temporal` on a water-tank recording, docs/temporal.md) and give it as tracker_lag_s in dataset.json";
    let alias = e.lag_scan.as_ref().filter(|s| s.alike_s.len() > 1);
    let reason = match alias {
        Some(s) if s.chosen_s.is_some() => {
            Some("other lags fit the recording as well as the one kept (an alias)")
        }
        Some(_) => {
            Some("the lag is ambiguous: lags an alias apart fit alike, none near the given one")
        }
        None => None,
    };
    if let (Some(reason), Some(s)) = (reason, alias) {
        let ms: Vec<String> = s
            .alike_s
            .iter()
            .map(|l| format!("{:+.1} ms", l * 1e3))
            .collect();
        v.add(
            Status::Check,
            reason.into(),
            Some(format!(
                "lags {} beyond the given tracker_lag_s fit alike: {MEASURE}",
                ms.join(", ")
            )),
        );
    }
    // A lag the recording cannot fix, that dataset.json does not give as exact: the
    // regions carry every lag it may be (docs/estimation.md), wide where the breath is fast.
    if e.lag_spread.is_some() {
        let within = e.lag_s.not_excluded95.map_or(String::new(), |[lo, hi]| {
            format!(
                " ({:+.0} … {:+.0} ms beyond the given one)",
                lo * 1e3,
                hi * 1e3
            )
        });
        v.add(
            Status::Check,
            "the lag is not identified: the phases' regions carry every lag the data cannot exclude".into(),
            Some(format!(
                "the recording cannot fix the tracker–image lag{within}; {MEASURE}, with its interval as tracker_lag_ci95_s"
            )),
        );
    }
    if e.lag_s
        .reason
        .as_deref()
        .is_some_and(|r| r.contains("search bound"))
    {
        v.add(
            Status::Check,
            "the lag estimate runs to its search bound".into(),
            Some(MEASURE.into()),
        );
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    (v[(n - 1) / 2] + v[n / 2]) / 2.0
}
