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
mod scan;
use crate::calibrate::stats::t975;
use fit::bounds;
pub use fit::{fit, sensitivities, Fit};
pub use problem::{smooth_pose, Problem};
pub use scan::{LagScan, LagTest, ALIAS_SHARE, FLAT_SHARE, RECENTRE_S, RIDGE_SHARE, WIDE_LAG_S};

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
    /// The lag only, offline: the lags (s, beyond the given tracker_lag_s) the data cannot
    /// exclude at 95 % ([`LagTest::not_excluded_s`]), the interval that holds the lag when
    /// it is not identified (when it is, [`Self::ci95`] lies within it, or is narrower than
    /// the test's grid); `None` when not tested or every grid lag is rejected.
    pub not_excluded95: Option<[f64; 2]>,
    /// The lag only: not identified, but the lags it may be (what the data cannot exclude,
    /// within dataset.json's `tracker_lag_ci95_s`) are one closed interval that leaves out
    /// the given lag, and dataset.json does not give the lag as exact: the interval's
    /// midpoint, applied (the regions carry the interval about it).
    pub midpoint: Option<f64>,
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
            not_excluded95: None,
            midpoint: None,
        }
    }

    /// Whether the estimate is applied: identified, and its 95 % interval excludes the
    /// nominal 0 (a correction the data cannot tell from none would only add its own
    /// noise to every marker).
    pub fn is_applied(&self) -> bool {
        (self.identifiable && self.ci95.is_some_and(|[lo, hi]| lo > 0.0 || hi < 0.0))
            || self.midpoint.is_some()
    }

    /// The value to apply: the estimate when [`Self::is_applied`], or the interval's
    /// [`Self::midpoint`], else the nominal 0.
    pub fn applied(&self) -> f64 {
        match (self.is_applied(), self.value, self.midpoint) {
            (true, Some(v), _) if self.identifiable => v,
            (true, _, Some(m)) => m,
            _ => 0.0,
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
    /// The score test of every lag of the wide scan (offline).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lag_test: Option<LagTest>,
    /// Per phase of the problem, the second moment of what a lag the data cannot exclude
    /// does to its rotation ([`scan::Grid::spread`]), when the lag is not applied and the
    /// test bounds it; the regions carry it instead of the lag's linearised variance.
    #[serde(skip)]
    pub lag_spread: Option<Vec<Option<[f64; 9]>>>,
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
        // A lag whose spread the regions carry is not linearised as well.
        !(a == 1 && est.lag_spread.is_some())
            && params[a].estimated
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
            not_excluded95: None,
            midpoint: None,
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
    let grid = (asked[1] && problem.wide_lag)
        .then(|| crate::stopwatch::stage("estimation: lag scan", || scan::grid(problem)))
        .flatten();
    let scan = grid.as_ref().and_then(scan::Grid::valleys);
    let test = grid
        .as_ref()
        .and_then(|g| crate::stopwatch::stage("estimation: lag test", || g.test(problem)));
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
            let f = crate::stopwatch::stage("estimation: fits", || fit(problem, only));
            rep[a] = reports(problem, &f, only)[a].clone();
            solo[a] = Some(f);
        }
    }
    if let Some(t) = &test {
        held_to(&mut rep[1], t);
    }
    let ok = [rep[0].identifiable, rep[1].identifiable];
    // With one identified alone, the other may be identified once the first is modelled
    // (a large lag's errors hide an offset): the joint fit is tried when both were asked,
    // one is identified and the other nearly, and taken when it identifies both.
    let mut joint: Option<Fit> = None;
    // Worth trying when the one not identified alone is within twice its resolution.
    let close = |a: usize| rep[a].half_width.is_some_and(|h| h <= 2.0 * res[a]);
    if asked[0] && asked[1] && ((ok[0] && (ok[1] || close(1))) || (ok[1] && close(0))) {
        let f = crate::stopwatch::stage("estimation: fits", || fit(problem, [true, true]));
        let mut r = reports(problem, &f, [true, true]);
        if let Some(t) = &test {
            held_to(&mut r[1], t);
        }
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
        if let Some(t) = &test {
            held_to(&mut lag_s, t);
        }
    }
    let lag_spread = match (&grid, &test) {
        (Some(g), Some(t)) => crate::stopwatch::stage("estimation: lag spread", || {
            unfixed(problem, g, t, &mut lag_s)
        }),
        _ => None,
    };
    let est = Estimated {
        lag_scan: scan,
        lag_test: test,
        lag_spread,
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

/// A lag not identified: what any lag it may be does to each phase ([`Estimated::lag_spread`]),
/// about the given lag or, where those lags are one closed interval without it, about its
/// midpoint (set in `lag`, and said in its reason); `None` for a lag identified, not
/// estimated, or given as exact.
fn unfixed(
    problem: &Problem<'_>,
    grid: &scan::Grid,
    test: &LagTest,
    lag: &mut ParamEstimate,
) -> Option<Vec<Option<[f64; 9]>>> {
    if !lag.estimated || lag.identifiable {
        return None;
    }
    let w = spread_window(problem.meta, test)?;
    lag.midpoint = midpoint(test, w);
    if let (Some(m), Some(r)) = (lag.midpoint, lag.reason.as_mut()) {
        r.push_str(&format!(
            "; they leave out the given lag: their midpoint, {:+.1} ms, is applied, and the regions carry {:+.0} … {:+.0} ms about it",
            m * 1e3,
            w[0] * 1e3,
            w[1] * 1e3
        ));
    }
    Some(grid.spread(problem, w, lag.midpoint.unwrap_or(0.0)))
}

/// The lags (beyond the given one, s) a lag the recording cannot fix may be, for the
/// regions: those the data do not exclude (the whole scan where it rejects every lag and
/// yet identifies none), within dataset.json's `tracker_lag_ci95_s` when it gives one (that
/// interval alone where the two do not meet); `None` for a lag given as exact.
fn spread_window(meta: &crate::recording::DatasetMeta, test: &LagTest) -> Option<[f64; 2]> {
    use crate::recording::LagKnown;
    let data = test.not_excluded_s.unwrap_or_else(|| {
        let ends = test.profile.first().zip(test.profile.last());
        ends.map_or([-WIDE_LAG_S, WIDE_LAG_S], |(a, b)| [a[0], b[0]])
    });
    match meta.tracker_lag_known {
        LagKnown::Given => None,
        LagKnown::Unknown => Some(data),
        LagKnown::Within([lo, hi]) => {
            let prior = [lo - meta.tracker_lag_s, hi - meta.tracker_lag_s];
            let both = [data[0].max(prior[0]), data[1].min(prior[1])];
            Some(if both[0] <= both[1] { both } else { prior })
        }
    }
}

/// The midpoint of the lags a lag not identified may be (`window`), when the test's set
/// is closed and whole there (every lag it tested inside not excluded) and the window
/// leaves out the given lag and is within ±[`LAG_BOUND_S`] of its middle.
fn midpoint(test: &LagTest, window: [f64; 2]) -> Option<f64> {
    let [lo, hi] = window;
    let whole = test
        .profile
        .iter()
        .filter(|p| p[0] > lo && p[0] < hi)
        .all(|p| p[1] <= 1.0);
    (test.not_excluded_s.is_some()
        && !test.open[0]
        && !test.open[1]
        && whole
        && (lo > 0.0 || hi < 0.0)
        && hi - lo <= 2.0 * LAG_BOUND_S)
        .then_some((lo + hi) / 2.0)
}

/// The lag's report held to the score test: an identified lag whose interval leaves out
/// lags the test cannot exclude (beyond its own half-width, within the local search's
/// ±[`LAG_BOUND_S`]; further ones are aliases) is not identified after all; one not
/// identified gets the test's interval, and its reason says so.
fn held_to(lag: &mut ParamEstimate, test: &LagTest) {
    if !lag.estimated {
        return;
    }
    lag.not_excluded95 = test.not_excluded_s;
    let accepted: Vec<f64> = test
        .profile
        .iter()
        .filter(|p| p[1] <= 1.0)
        .map(|p| p[0])
        .collect();
    let ms = |v: f64| v * 1e3;
    let range = |[lo, hi]: [f64; 2]| {
        format!(
            "the data cannot exclude lags from {:+.0}{} to {:+.0}{} ms beyond the given tracker_lag_s (a score test of each lag of the scan)",
            ms(lo),
            if test.open[0] { " (the scan's end)" } else { "" },
            ms(hi),
            if test.open[1] { " (the scan's end)" } else { "" },
        )
    };
    if let (true, Some([lo, hi])) = (lag.identifiable, lag.ci95) {
        // The test's set may be a little wider than the fit's interval, not twice it;
        // lags beyond the local search's reach are aliases, the wide scan's to say.
        let slack = (hi - lo) / 2.0;
        let centre = lag.fitted.unwrap_or(0.0);
        let off: Vec<f64> = accepted
            .iter()
            .copied()
            .filter(|&l| (l - centre).abs() <= LAG_BOUND_S)
            .filter(|&l| l < lo - slack || l > hi + slack)
            .collect();
        if off.is_empty() {
            return;
        }
        lag.identifiable = false;
        lag.value = None;
        lag.ci95 = None;
        lag.reason = Some(format!(
            "its fit gives {:+.2} ms ± {:.2} ms, but {}: the lag is not identified",
            ms(lag.fitted.unwrap_or(0.0)),
            ms(lag.half_width.unwrap_or(0.0)),
            test.not_excluded_s.map_or_else(String::new, range)
        ));
    } else if let Some(r) = test.not_excluded_s {
        let why = lag.reason.take().unwrap_or_default();
        lag.reason = Some(format!("{why}; {}", range(r)));
    }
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
