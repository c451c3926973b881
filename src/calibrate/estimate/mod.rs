//! What a rig gets wrong, estimated from the recording itself: the axial echo-to-centre
//! offset and the tracker–image lag, shared by every phase, fitted jointly with the
//! per-phase rotations (docs/estimation.md).
//!
//! Uses the recording, the geometry, the detector's parameters, the solver and the
//! calibration's shared types ([`super::config`], [`super::frames`]); the pipeline and
//! the live engine call it.
//! `problem.rs` holds the problem, `fit.rs` the fit, `apply.rs` the estimates applied.
//!
//! Model. A detected marker at pixel `(u, v)` (its centre found one nominal radius below
//! the near-surface echo) is at `(u, v + δ/k_v)`: `δ` (mm) is what "one radius above the
//! centre" gets wrong for this probe and ball — a ball larger than dataset.json says, an
//! echo that peaks below the apex, a detector's leading-edge bias. A frame stamped `t`
//! was taken at tracker time `t − L`: its pose is interpolated there. Every phase keeps
//! its own rotation; `(δ, L)` are common to all.
//!
//! Fit. The residuals are the calibration's own (its fitness mode; a frame's pose
//! interpolated between the two tracker samples around `t − L`), with each phase's
//! rotation eliminated by its Schur complement. Per phase: residuals `r`, their Jacobian
//! `J` in the phase's parameters and `X` in the shared ones (central differences), and
//! `X̃ = X − J(JᵀJ)⁻¹JᵀX`. The lag's derivative of an interpolation between noisy
//! samples is mostly the noise's own "velocity", and it is correlated with the very
//! noise in `r` (the same two samples): least squares on it fits the noise (a lag of
//! several ms on data with none, with a confident interval). So the lag is found by
//! instrumental variables: its instrument `Z` is the derivative along a smooth
//! trajectory (a local quadratic regression over ± [`SMOOTH_WINDOW_S`]) that leaves out
//! the two samples each residual uses; the offset is its own instrument. The estimate
//! solves `Σ Z̃ᵀ r = 0` by Newton steps `Δs = −(Σ Z̃ᵀX̃)⁻¹ Σ Z̃ᵀ r`, each phase following
//! by its linear prediction `Δθ = −(JᵀJ)⁻¹Jᵀ(r + XΔs)` and then refined at the new point
//! by the solver's own least squares (variable projection). Then every phase is polished
//! by the solver's refinement at the final `(δ, L)`.
//!
//! Uncertainty. The covariance of `(δ, L)` is the cluster-robust sandwich
//! `M⁻¹ (Σ_c g_c g_cᵀ) M⁻ᵀ · G/(G−1)`, `M = Σ Z̃ᵀX̃`, `g_c = Σ_{p∈c} Z̃ᵀr` over clusters
//! of [`CLUSTER_PHASES`] consecutive phases: tracker noise is shared by a frame's markers
//! and drifts slowly, so neither markers nor phases are independent; the 95 % interval
//! uses Student's t with `G − 1` degrees of freedom.
//!
//! Applied. An identified parameter is applied when its interval excludes 0; one
//! consistent with the nominal model is reported and left at 0.
//!
//! Identifiability. A parameter is identified when its interval is narrower than its
//! resolution (± [`LAG_RESOLUTION_FRAMES`] of a frame period, ± [`OFFSET_RESOLUTION_MM`])
//! and its estimate stays inside the search bounds; otherwise it is reported as not
//! identified, with why, and not applied. Each is judged alone first, then those
//! identified alone are fitted together and judged again (an unidentified lag must not
//! drag a well-identified offset). A recording whose probe barely moves against the
//! breast cannot fix a lag: each phase's rotation absorbs it.

use nalgebra::DMatrix;
use serde::Serialize;

pub mod apply;
mod fit;
mod problem;
use crate::calibrate::stats::t975;
use fit::bounds;
pub use fit::{fit, sensitivities, Fit};
pub use problem::{smooth_pose, Problem};

/// The lag is searched within ±this (s).
pub const LAG_BOUND_S: f64 = 0.1;
/// The offset is searched within ±this many ball radii.
pub const OFFSET_BOUND_RADII: f64 = 1.0;
/// A lag is identified when its 95 % interval is within ± this share of a frame period.
pub const LAG_RESOLUTION_FRAMES: f64 = 0.1;
/// An offset is identified when its 95 % interval is within ± this (mm): half the
/// echo-to-centre error that a 0.1 mm marker localisation budget allows either way.
pub const OFFSET_RESOLUTION_MM: f64 = 0.05;
/// The most one Newton step moves the offset (ball radii) and the lag (s).
pub const MAX_STEP_RADII: f64 = 0.25;
pub const MAX_STEP_LAG_S: f64 = 0.025;
/// Consecutive phases per cluster of the robust covariance (neighbouring phases share
/// the tracker's slow errors; the robot's out-of-plane drift is a per-frame nuisance of
/// the fit itself, see [`Problem`]'s linearisation).
pub const CLUSTER_PHASES: usize = 5;
/// The lag's instrument: a local quadratic regression of the tracker's samples over
/// ± this (s), or ± [`SMOOTH_SPACINGS`] of their median spacing if longer.
pub const SMOOTH_WINDOW_S: f64 = 0.1;
pub const SMOOTH_SPACINGS: f64 = 4.0;
/// Gauss–Newton iterations at most.
pub const MAX_ITERATIONS: usize = 30;
/// Central-difference steps: offset (mm), lag on the interpolation (s; small, within
/// one sample interval nearly always), lag on the instrument's trajectory (s), rotation
/// parameters.
const STEP_OFFSET_MM: f64 = 1e-3;
const STEP_LAG_S: f64 = 1e-4;
const STEP_INSTRUMENT_S: f64 = 5e-3;
const STEP_PARAM: f64 = 1e-6;

/// Which shared parameters to estimate (`calibrate --estimate`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum EstimateMode {
    /// Both, keeping what the data identify (the default).
    Auto,
    /// None: the nominal model (offset 0, lag 0).
    None,
    Offset,
    Lag,
    /// Both, as asked.
    Both,
}

impl EstimateMode {
    /// `auto`, `none`, `offset`, `lag`, `offset,lag` (either order).
    pub fn parse(s: &str) -> Result<Self, String> {
        let mut words: Vec<&str> = s.split(',').map(str::trim).collect();
        words.sort_unstable();
        words.dedup();
        match words.as_slice() {
            ["auto"] => Ok(EstimateMode::Auto),
            ["none"] => Ok(EstimateMode::None),
            ["offset"] => Ok(EstimateMode::Offset),
            ["lag"] => Ok(EstimateMode::Lag),
            ["lag", "offset"] => Ok(EstimateMode::Both),
            _ => Err(format!(
                "{s:?}: expected auto, none, offset, lag or offset,lag"
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            EstimateMode::Auto => "auto",
            EstimateMode::None => "none",
            EstimateMode::Offset => "offset",
            EstimateMode::Lag => "lag",
            EstimateMode::Both => "offset,lag",
        }
    }

    /// (offset, lag) asked for.
    pub fn asked(self) -> [bool; 2] {
        match self {
            EstimateMode::Auto | EstimateMode::Both => [true, true],
            EstimateMode::None => [false, false],
            EstimateMode::Offset => [true, false],
            EstimateMode::Lag => [false, true],
        }
    }
}

/// One frame as the estimation sees it.
#[derive(Debug, Clone)]
pub struct FrameInput {
    pub sequence: u8,
    pub timestamp_s: f64,
    /// Identified ball centres as detected (nominal radius), marker 1 first.
    pub markers: Vec<Option<[f64; 2]>>,
}

/// One solved phase: its frames (indices into the frame list) and rotation parameters.
#[derive(Debug, Clone)]
pub struct PhaseInput {
    pub frames: [Option<usize>; 2],
    pub params: Vec<f64>,
}

/// One shared parameter's estimate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ParamEstimate {
    /// Whether it was estimated at all.
    pub estimated: bool,
    /// The estimate, when identified (`None`: not identified, or not estimated).
    pub value: Option<f64>,
    /// Its 95 % interval, when identified.
    pub ci95: Option<[f64; 2]>,
    pub identifiable: bool,
    /// The fit's value, its standard error and the interval's half-width, whatever the
    /// verdict (for the record; only an identified value is applied).
    pub fitted: Option<f64>,
    pub std_error: Option<f64>,
    pub half_width: Option<f64>,
    /// The half-width at most for it to count as identified.
    pub resolution: f64,
    /// The search bounds.
    pub bounds: [f64; 2],
    /// Why it is not identified.
    pub reason: Option<String>,
}

impl ParamEstimate {
    fn not_estimated(resolution: f64, bounds: [f64; 2]) -> Self {
        ParamEstimate {
            estimated: false,
            value: None,
            ci95: None,
            identifiable: false,
            fitted: None,
            std_error: None,
            half_width: None,
            resolution,
            bounds,
            reason: Some("not estimated".into()),
        }
    }

    /// Whether the estimate is applied: identified, and its 95 % interval excludes the
    /// nominal 0 (a correction the data cannot tell from none would only add its own
    /// noise to every marker).
    pub fn is_applied(&self) -> bool {
        self.identifiable && self.ci95.is_some_and(|[lo, hi]| lo > 0.0 || hi < 0.0)
    }

    /// The value to apply: the estimate when [`Self::is_applied`], else the nominal 0.
    pub fn applied(&self) -> f64 {
        if self.is_applied() {
            self.value.unwrap_or(0.0)
        } else {
            0.0
        }
    }
}

/// The `estimated` block of a result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Estimated {
    pub mode: EstimateMode,
    pub offset_mm: ParamEstimate,
    pub lag_s: ParamEstimate,
    /// Newton iterations of the last fit, and whether it converged.
    pub iterations: usize,
    pub converged: bool,
    /// Frames and phases the fit used (frames without a tracker pose over the whole lag
    /// range are left out of it).
    pub frames_used: usize,
    pub phases_used: usize,
    /// Residual RMS of the calibration's components, mm, with the nominal model and with
    /// the estimates applied.
    pub rms_before_mm: f64,
    pub rms_after_mm: f64,
    /// The wide scan of the lag (offline): its valley and any alias.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lag_scan: Option<LagScan>,
}

/// The wide scan of the lag: the residual cost, every phase's rotation refitted, over
/// ±[`WIDE_LAG_S`] beyond the given lag on a grid of [`LagScan::step_s`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LagScan {
    /// The grid's lowest cost's lag, s.
    pub best_s: f64,
    /// Every valley that fits alike (its cost above the lowest by at most [`ALIAS_SHARE`]
    /// of the lowest's depth, a ridge of [`RIDGE_SHARE`] of it between them), nearest the
    /// given lag first, the lowest among them: more than one is an alias (a sweep's or a
    /// breath's period).
    pub alike_s: Vec<f64>,
    /// Where the local fit looks (±[`LAG_BOUND_S`] about it): the valley nearest the
    /// given lag when it lies within ±[`LAG_BOUND_S`] of it or is the only one; `None`
    /// when valleys alike all lie further (the lag is then not estimated).
    pub chosen_s: Option<f64>,
    pub step_s: f64,
    /// Frames with a tracker pose over the whole scan (the scan's; the fit uses its own).
    pub frames_used: usize,
    /// `[lag s, cost / cost at 0]` per grid point, the cost smoothed over ±2 points.
    pub profile: Vec<[f64; 2]>,
}

/// The wide scan reaches ±this beyond the given lag (s).
pub const WIDE_LAG_S: f64 = 0.5;
/// A scanned valley further than this from 0 (s) moves the local fit's centre there; one
/// nearer leaves the fit where it always started (0), within its ±[`LAG_BOUND_S`].
pub const RECENTRE_S: f64 = LAG_BOUND_S;
/// A valley whose cost is above the lowest by at most this share of the lowest's depth
/// (the median cost less the lowest) fits alike.
pub const ALIAS_SHARE: f64 = 0.25;
/// …and is parted from it by a ridge at least this share of that depth above it (a wiggle of
/// the noise is not a valley).
pub const RIDGE_SHARE: f64 = 0.5;
/// A profile whose depth (its median cost less its lowest) is within this share of its
/// lowest is flat: nothing to scan for (the local fit says why the lag is not identified).
/// A probe held still on the breast: 0.025; a robot's ±0.8 mm wobble alone: 0.19.
pub const FLAT_SHARE: f64 = 0.1;

/// The wide scan ([`LagScan`]); `None` when too few frames have a pose over it or the
/// profile is flat.
fn scan_lag(problem: &Problem<'_>) -> Option<LagScan> {
    let fps = problem.meta.fps;
    let step = (0.5 / fps).max(0.01);
    let n = (WIDE_LAG_S / step).floor() as i64;
    let lags: Vec<f64> = (-n..=n).map(|k| k as f64 * step).collect();
    // Frames with a pose at every lag of the grid.
    let usable: Vec<bool> = crate::par::map(problem.frames, |f| {
        let samples = problem.samples(f.sequence);
        lags.iter().all(|l| {
            let t = problem.meta.tracker_time(f.timestamp_s) - l;
            crate::recording::pose_at(samples, t, problem.meta.max_pose_gap_s).is_ok()
        })
    });
    let phases: Vec<&PhaseInput> = problem
        .phases
        .iter()
        .filter(|p| {
            p.frames.iter().flatten().count() > 0 && p.frames.iter().flatten().all(|&i| usable[i])
        })
        .collect();
    let frames_used = usable.iter().filter(|&&u| u).count();
    if phases.len() < 2 * CLUSTER_PHASES {
        return None;
    }
    let costs: Vec<f64> = lags
        .iter()
        .map(|&l| {
            let points = problem.points_at([0.0, l], &usable, problem::Trajectory::Interpolated);
            crate::par::map(&phases, |p| {
                let obs = problem.observations(p, &points);
                let refined = crate::solve::refine::refine(
                    problem.rotation,
                    problem.fitness,
                    &p.params,
                    &obs,
                );
                let mut r = Vec::new();
                crate::solve::fitness::residuals(
                    problem.rotation,
                    problem.fitness,
                    &refined.params,
                    &obs,
                    &mut r,
                );
                r.iter().map(|e| e * e).sum::<f64>()
            })
            .iter()
            .sum()
        })
        .collect();
    // The interpolation's own ripple (a frame on a tracker sample sees one sample's noise,
    // between two their average's, alternating from one grid point to the next): smoothed
    // out by the binomial [1 4 6 4 1]/16 (which cancels that alternation exactly) before
    // any valley is read; the ends keep the weights that fall inside.
    let weights = [1.0, 4.0, 6.0, 4.0, 1.0];
    let costs: Vec<f64> = (0..costs.len())
        .map(|i| {
            let (mut sum, mut w) = (0.0, 0.0);
            for (k, wk) in weights.iter().enumerate() {
                if let Some(c) = (i + k).checked_sub(2).and_then(|j| costs.get(j)) {
                    sum += wk * c;
                    w += wk;
                }
            }
            sum / w
        })
        .collect();
    let (best, &low) = costs.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
    let mut sorted = costs.clone();
    sorted.sort_by(f64::total_cmp);
    let depth = sorted[sorted.len() / 2] - low;
    if !(low.is_finite() && depth.is_finite()) || depth <= FLAT_SHARE * low {
        return None;
    }
    // Valleys: local minima of the grid (its ends count), as low as the lowest.
    let last = costs.len() - 1;
    let mut alike: Vec<f64> = (0..=last)
        .filter(|&j| {
            (j == 0 || costs[j] <= costs[j - 1]) && (j == last || costs[j] <= costs[j + 1])
        })
        .filter(|&j| {
            // A valley of its own: a ridge of half the depth between it and the lowest.
            let ridge = costs[j.min(best)..=j.max(best)]
                .iter()
                .copied()
                .fold(f64::MIN, f64::max);
            j == best
                || (costs[j] - low <= ALIAS_SHARE * depth
                    && ridge - costs[j] >= RIDGE_SHARE * depth
                    && j.abs_diff(best) >= 3)
        })
        .map(|j| lags[j])
        .collect();
    alike.sort_by(|a, b| a.abs().total_cmp(&b.abs()));
    let chosen_s = match alike.as_slice() {
        [only] => Some(*only),
        [near, ..] if near.abs() <= LAG_BOUND_S => Some(*near),
        _ => None,
    };
    let at_zero = costs[n as usize].max(f64::MIN_POSITIVE);
    Some(LagScan {
        best_s: lags[best],
        alike_s: alike,
        chosen_s,
        step_s: step,
        frames_used,
        profile: lags
            .iter()
            .zip(&costs)
            .map(|(&l, &c)| [l, c / at_zero])
            .collect(),
    })
}

impl Estimated {
    /// The (offset, lag) to apply.
    pub fn applied(&self) -> [f64; 2] {
        [self.offset_mm.applied(), self.lag_s.applied()]
    }
}

/// The shared parameters' error covariance about the values applied, and which ones it
/// covers (offset first): every estimated parameter with a standard error. Its block is
/// the chosen fit's covariance where that fit fitted it, else the parameter's own fit's
/// variance; to it is added `m mᵀ`, `m = fitted − applied`, so a parameter left at 0 (not
/// identified, or consistent with none) contributes its whole second moment about 0: a
/// phase's interval then covers what an unresolved lag or offset may do to its rotation.
pub fn error_covariance(est: &Estimated, chosen: &Fit) -> ([bool; 2], Option<DMatrix<f64>>) {
    let params = [&est.offset_mm, &est.lag_s];
    let applied = est.applied();
    let mask: [bool; 2] = std::array::from_fn(|a| {
        params[a].estimated
            && params[a].fitted.is_some_and(f64::is_finite)
            && params[a].std_error.is_some_and(f64::is_finite)
    });
    let act: Vec<usize> = (0..2).filter(|&a| mask[a]).collect();
    if act.is_empty() {
        return (mask, None);
    }
    // Row of parameter `a` in the chosen fit's covariance.
    let row = |a: usize| -> Option<usize> {
        chosen.active[a].then(|| (0..a).filter(|&b| chosen.active[b]).count())
    };
    let k = act.len();
    let mut c = DMatrix::<f64>::zeros(k, k);
    for (i, &a) in act.iter().enumerate() {
        for (j, &b) in act.iter().enumerate() {
            let from_fit = match (row(a), row(b), chosen.cov.as_ref()) {
                (Some(ra), Some(rb), Some(cov)) => Some(cov[(ra, rb)]),
                _ => None,
            };
            c[(i, j)] = match from_fit {
                Some(v) => v,
                None if a == b => params[a].std_error.map_or(0.0, |s| s * s),
                None => 0.0,
            };
        }
    }
    let m: Vec<f64> = act
        .iter()
        .map(|&a| params[a].fitted.unwrap_or(0.0) - applied[a])
        .collect();
    for i in 0..k {
        for j in 0..k {
            c[(i, j)] += m[i] * m[j];
        }
    }
    (mask, Some(c))
}

/// Each active parameter's report from a fit.
fn reports(problem: &Problem<'_>, fit: &Fit, active: [bool; 2]) -> [ParamEstimate; 2] {
    let bnd = bounds(problem);
    let res = [
        OFFSET_RESOLUTION_MM,
        LAG_RESOLUTION_FRAMES / problem.meta.fps,
    ];
    let q = t975(fit.clusters.saturating_sub(1));
    let mut col = 0;
    std::array::from_fn(|a| {
        if !active[a] {
            return ParamEstimate::not_estimated(res[a], bnd[a]);
        }
        let c = col;
        col += 1;
        let se = fit.cov.as_ref().map(|m| m[(c, c)].max(0.0).sqrt());
        let hw = se.map(|s| q * s);
        let v = fit.s[a];
        let (unit, scale) = if a == 0 { ("mm", 1.0) } else { ("ms", 1e3) };
        let reason = if fit.at_bound[a]
            || (v - bnd[a][0]).abs() < 1e-12
            || (v - bnd[a][1]).abs() < 1e-12
        {
            Some(format!(
                "the estimate runs to its search bound ({:+.3} {unit}); the data do not fix it within [{:.3}, {:.3}] {unit}",
                v * scale,
                bnd[a][0] * scale,
                bnd[a][1] * scale
            ))
        } else if let Some(h) = hw.filter(|h| h.is_finite()) {
            (h > res[a]).then(|| {
                let why = if a == 1 {
                    "the probe moves too little against the breast for the data to fix a lag (each phase's rotation absorbs it)"
                } else {
                    "the markers' positions do not fix an axial offset (the paper's fitness uses only their out-of-plane coordinate)"
                };
                format!(
                    "its 95 % interval (±{:.3} {unit}) is wider than the ±{:.3} {unit} that would fix it: {why}",
                    h * scale,
                    res[a] * scale
                )
            })
        } else {
            Some("the data carry no information on it (singular)".into())
        };
        let identifiable = reason.is_none();
        ParamEstimate {
            estimated: true,
            value: identifiable.then_some(v),
            ci95: identifiable.then(|| {
                let h = hw.unwrap_or(0.0);
                [v - h, v + h]
            }),
            identifiable,
            fitted: Some(v),
            std_error: se,
            half_width: hw,
            resolution: res[a],
            bounds: bnd[a],
            reason,
        }
    })
}

/// Estimates what `mode` asks for and keeps what the data identify: each asked
/// parameter is fitted alone and judged; those identified alone are fitted together and
/// judged again, and if the joint fit loses one, the other keeps its own fit. Returns the
/// report and the fit whose parameters are applied ([`Estimated::applied`]).
pub fn estimate(problem: &Problem<'_>, mode: EstimateMode) -> (Estimated, Fit) {
    let asked = mode.asked();
    // The wide scan first (offline): where the lag's valley is, or that two valleys fit
    // alike (an alias), before the local fit looks within ±LAG_BOUND_S of it.
    let scan = (asked[1] && problem.wide_lag)
        .then(|| scan_lag(problem))
        .flatten();
    let recentred = scan
        .as_ref()
        .and_then(|s| s.chosen_s)
        .filter(|c| c.abs() > RECENTRE_S)
        .map(|c| problem.recentred(c));
    let problem = recentred.as_ref().unwrap_or(problem);
    let ambiguous = scan
        .as_ref()
        .filter(|s| s.chosen_s.is_none())
        .map(|s| s.alike_s.clone());
    let asked = [asked[0], asked[1] && ambiguous.is_none()];
    let bnd = bounds(problem);
    let res = [
        OFFSET_RESOLUTION_MM,
        LAG_RESOLUTION_FRAMES / problem.meta.fps,
    ];
    let none = || fit(problem, [false, false]);
    let mut rep: [ParamEstimate; 2] =
        std::array::from_fn(|a| ParamEstimate::not_estimated(res[a], bnd[a]));
    let mut solo: [Option<Fit>; 2] = [None, None];
    for a in 0..2 {
        if asked[a] {
            let only = [a == 0, a == 1];
            let f = fit(problem, only);
            rep[a] = reports(problem, &f, only)[a].clone();
            solo[a] = Some(f);
        }
    }
    let ok = [rep[0].identifiable, rep[1].identifiable];
    // With one identified alone, the other may be identified once the first is modelled
    // (a large lag's errors hide an offset): the joint fit is tried when both were asked,
    // one is identified and the other nearly, and taken when it identifies both.
    let mut joint: Option<Fit> = None;
    // Worth trying when the one not identified alone is within twice its resolution.
    let close = |a: usize| rep[a].half_width.is_some_and(|h| h <= 2.0 * res[a]);
    if asked[0] && asked[1] && ((ok[0] && (ok[1] || close(1))) || (ok[1] && close(0))) {
        let f = fit(problem, [true, true]);
        let r = reports(problem, &f, [true, true]);
        if r[0].identifiable && r[1].identifiable {
            rep = r;
            joint = Some(f);
        } else if ok[0] && ok[1] {
            // Identified alone, confounded together: keep the better-determined one.
            let rel = |a: usize| rep[a].half_width.unwrap_or(f64::INFINITY) / res[a];
            let keep = if rel(0) <= rel(1) { 0 } else { 1 };
            let drop = 1 - keep;
            rep[drop].identifiable = false;
            rep[drop].value = None;
            rep[drop].ci95 = None;
            rep[drop].reason = Some(format!(
                "identified alone, but not together with the {}: the two are confounded in these data",
                if keep == 0 { "offset" } else { "lag" }
            ));
        }
    }
    let ok = [rep[0].identifiable, rep[1].identifiable];
    let chosen = match (joint, ok) {
        (Some(f), _) => f,
        (None, [true, false]) => solo[0].take().unwrap_or_else(none),
        (None, [false, true]) => solo[1].take().unwrap_or_else(none),
        _ => none(),
    };
    let [offset_mm, mut lag_s] = rep;
    if let Some(alike) = ambiguous {
        let ms: Vec<String> = alike
            .iter()
            .map(|l| format!("{:+.1} ms", l * 1e3))
            .collect();
        lag_s.estimated = true;
        lag_s.reason = Some(format!(
            "lags {} beyond the given tracker_lag_s fit alike (an alias at the sweep's or the breath's period), none within ±{:.0} ms of it: the recording cannot tell which; measure the lag and give it as tracker_lag_s",
            ms.join(", "),
            LAG_BOUND_S * 1e3
        ));
    }
    let est = Estimated {
        lag_scan: scan,
        mode,
        offset_mm,
        lag_s,
        iterations: chosen.iterations,
        converged: chosen.converged,
        frames_used: chosen.frames_used,
        phases_used: chosen.phases_used,
        rms_before_mm: chosen.rms_before,
        rms_after_mm: chosen.rms_after,
    };
    (est, chosen)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t_quantiles() {
        // Tables: t(0.975; 5) = 2.571, t(0.975; 10) = 2.228, t(0.975; 30) = 2.042.
        assert!((t975(5) - 2.571).abs() < 0.01, "{}", t975(5));
        assert!((t975(10) - 2.228).abs() < 0.003, "{}", t975(10));
        assert!((t975(30) - 2.042).abs() < 0.001, "{}", t975(30));
    }

    #[test]
    fn modes_parse() {
        assert_eq!(EstimateMode::parse("lag,offset"), Ok(EstimateMode::Both));
        assert_eq!(EstimateMode::parse("offset"), Ok(EstimateMode::Offset));
        assert_eq!(EstimateMode::parse("none"), Ok(EstimateMode::None));
        assert!(EstimateMode::parse("offset,tilt").is_err());
        assert!(EstimateMode::parse("").is_err());
    }
}
