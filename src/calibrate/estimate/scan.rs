//! The wide scan of the lag (offline, docs/estimation.md): on a grid over ±[`WIDE_LAG_S`]
//! beyond the given lag, every phase refitted at each lag; from it the residual cost's
//! valleys ([`LagScan`]: where the local fit looks, and any alias) and a score test of
//! every lag ([`LagTest`]: the lags the data cannot exclude, an interval that holds where
//! the local fit cannot identify the lag), and how far each phase's rotation moves across
//! those lags ([`Grid::spread`]).
//!
//! The score test. At a trial lag `L₀`, with every phase's rotation refitted there, the
//! instrumental-variables score `g = Σ Z̃ᵀ r` (the fit's own, [`super::fit`]) has mean 0 when
//! `L₀` is the truth, whatever the data say about other lags; its cluster-robust
//! t statistic `Σ_c g_c / √(Σ_c g_c² · G/(G−1))` is then Student's t with `G − 1` degrees
//! of freedom. The lags it does not reject at 95 % are a confidence set that stays valid
//! when the lag is weakly identified or not at all (the Anderson–Rubin construction),
//! where the fit's own interval, from the score's slope, does not: a probe still against
//! the breast gives the slope no information and the fit an interval about the wrong
//! lag. With no information every lag passes, and the set is the whole scan.

use nalgebra::Matrix3;
use serde::Serialize;

use super::problem::{PointSets, Points, Trajectory};
use super::*;
use crate::geometry::{breast_rotation, rotation_vector};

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

/// The wide scan's valleys: the residual cost, every phase's rotation refitted, over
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

/// The score test of every lag of the scan's grid (see the module's docs).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LagTest {
    /// The lags beyond the given tracker_lag_s (s) the data cannot exclude at 95 %: the
    /// hull of the grid lags the test does not reject, widened by one grid step either
    /// way and kept within the grid (`None`: the test rejects every grid lag, as it does
    /// about a well-identified lag whose interval falls between two grid points).
    pub not_excluded_s: Option<[f64; 2]>,
    /// Whether that set reaches the first or last lag tested: the data do not bound the
    /// lag on that side within the scan.
    pub open: [bool; 2],
    /// Grid lags not rejected, and tested.
    pub accepted: usize,
    pub tested: usize,
    /// The fewest clusters of [`CLUSTER_PHASES`] phases behind a lag's test.
    pub clusters: usize,
    /// The test's step: [`TEST_STRIDE`] of the scan's grid.
    pub step_s: f64,
    /// `[lag s, |t| / t(0.975, G−1)]` per tested grid lag: at most 1 is not excluded.
    pub profile: Vec<[f64; 2]>,
}

/// The scan's grid: per lag, the cost, every phase's refitted parameters and the test.
#[derive(Debug, Clone)]
pub(super) struct Grid {
    pub(super) lags: Vec<f64>,
    pub(super) step: f64,
    pub(super) costs: Vec<f64>,
    /// Per lag, per phase of the problem, its parameters refitted there (`None`: a phase
    /// with a frame not covered over the whole scan).
    params: Vec<Vec<Option<Vec<f64>>>>,
    /// Per lag, the score's t statistic and its clusters (`None`: too few clusters).
    score: Vec<Option<(f64, usize)>>,
    frames_used: usize,
}

/// The grid ([`Grid`]); `None` when fewer than two clusters' worth of phases have every
/// frame covered over the whole scan (the cost's profile is theirs; the test and the
/// refitted rotations, at each lag, every phase's whose frames have a pose there).
pub(super) fn grid(problem: &Problem<'_>) -> Option<Grid> {
    let fps = problem.meta.fps;
    let step = (0.5 / fps).max(0.01);
    let n = (WIDE_LAG_S / step).floor() as i64;
    let lags: Vec<f64> = (-n..=n).map(|k| k as f64 * step).collect();
    // Per frame, per lag, whether it has a pose there.
    let posed: Vec<Vec<bool>> = crate::par::map(problem.frames, |f| {
        lags.iter().map(|&l| posed_at(problem, f, l)).collect()
    });
    let covered = |p: &PhaseInput, k: usize| {
        p.frames.iter().flatten().count() > 0 && p.frames.iter().flatten().all(|&i| posed[i][k])
    };
    // The phases covered at every lag: the cost's.
    let whole: Vec<bool> = problem
        .phases
        .iter()
        .map(|p| (0..lags.len()).all(|k| covered(p, k)))
        .collect();
    if whole.iter().filter(|&&w| w).count() < 2 * CLUSTER_PHASES {
        return None;
    }
    let frames_used = posed.iter().filter(|v| v.iter().all(|&b| b)).count();
    let m = lags.len();
    // Every lag's points, on all cores; then every phase across the lags, on all cores:
    // from lag 0 outwards both ways, each lag's refit starting from the phase's at the
    // neighbouring lag (a phase's rotation moves little from one lag to the next), the
    // upper sweep again from lag 0's.
    let usable: Vec<Vec<bool>> = (0..m)
        .map(|k| posed.iter().map(|v| v[k]).collect())
        .collect();
    // The test every [`TEST_STRIDE`] grid lags (lag 0 among them; its ends refined).
    let scored = |k: usize| (k as i64 - n) % TEST_STRIDE as i64 == 0;
    let ks: Vec<usize> = (0..m).collect();
    let sets: Vec<PointSets> = crate::par::map(&ks, |&k| {
        point_sets(problem, lags[k], &usable[k], scored(k), false)
    });
    let zero = n as usize;
    let walked: Vec<Vec<Refit>> = crate::par::map(&problem.phases, |p: &PhaseInput| {
        let mut per: Vec<Refit> = vec![None; m];
        let mut from = p.params.clone();
        for k in (0..=zero).rev().chain(zero + 1..m) {
            if k == zero + 1 {
                if let Some(x) = &per[zero] {
                    from.clone_from(&x.1);
                }
            }
            per[k] = refit(problem, p, &from, &sets[k], &usable[k], scored(k));
            if let Some(x) = &per[k] {
                from.clone_from(&x.1);
            }
        }
        per
    });
    let mut costs = vec![0.0; m];
    let mut params: Vec<Vec<Option<Vec<f64>>>> = vec![Vec::new(); m];
    let mut score = vec![None; m];
    for k in 0..m {
        let per: Vec<Refit> = walked.iter().map(|w| w[k].clone()).collect();
        costs[k] = per
            .iter()
            .zip(&whole)
            .filter(|(_, &w)| w)
            .filter_map(|(x, _)| x.as_ref().map(|x| x.0))
            .sum();
        score[k] = score_of(&per);
        params[k] = per.into_iter().map(|x| x.map(|x| x.1)).collect();
    }
    Some(Grid {
        lags,
        step,
        costs,
        params,
        score,
        frames_used,
    })
}

/// Whether frame `f` has a tracker pose at lag `l` (s).
fn posed_at(problem: &Problem<'_>, f: &FrameInput, l: f64) -> bool {
    let t = problem.meta.tracker_time(f.timestamp_s) - l;
    crate::recording::pose_at(problem.samples(f.sequence), t, problem.meta.max_pose_gap_s).is_ok()
}

/// One phase refitted at a lag: its cost, its parameters, its score (`None`: no
/// linearisation).
type Refit = Option<(f64, Vec<f64>, Option<f64>)>;

/// The points every phase's refit at lag `l` (s) uses, on the frames `usable` there (on
/// all cores when `spread`, else on this thread); with the instrument's pair when
/// `scored`.
fn point_sets(
    problem: &Problem<'_>,
    l: f64,
    usable: &[bool],
    scored: bool,
    spread: bool,
) -> PointSets {
    let s = [0.0, l];
    let points = |s: [f64; 2], used: &[bool], how: Trajectory| -> Points {
        if spread {
            problem.points_at(s, used, how)
        } else {
            problem.points_at_here(s, used, how)
        }
    };
    let h = STEP_INSTRUMENT_S;
    let base = points(s, usable, Trajectory::Interpolated);
    // The instrument's pair (the score needs only `Z`: it stands in for `X` too).
    let shifted = if scored {
        let zp = points(s, usable, Trajectory::Instrument(-h));
        let zm = points(s, usable, Trajectory::Instrument(h));
        vec![[(zp.clone(), zm.clone(), h), (zp, zm, h)]]
    } else {
        Vec::new()
    };
    PointSets { base, shifted }
}

/// Every phase refitted at lag `l` (s) from `from` (its parameters, per phase), on the
/// frames `usable` there (a phase with a frame not usable is left out): cost, parameters
/// and, when `scored`, the instrumental-variables score.
fn at_lag(
    problem: &Problem<'_>,
    l: f64,
    usable: &[bool],
    scored: bool,
    from: &[Vec<f64>],
) -> Vec<Refit> {
    let sets = point_sets(problem, l, usable, scored, true);
    let phases: Vec<(&PhaseInput, &Vec<f64>)> = problem.phases.iter().zip(from).collect();
    crate::par::map(&phases, |&(p, start)| {
        refit(problem, p, start, &sets, usable, scored)
    })
}

/// One phase refitted from `start` on `sets`' points ([`at_lag`]).
fn refit(
    problem: &Problem<'_>,
    p: &PhaseInput,
    start: &[f64],
    sets: &PointSets,
    usable: &[bool],
    scored: bool,
) -> Refit {
    let mut frames = p.frames.iter().flatten();
    if frames.clone().next().is_none() || frames.any(|&i| !usable[i]) {
        return None;
    }
    let obs = problem.observations(p, &sets.base);
    let refined = crate::solve::refine::refine(problem.rotation, problem.fitness, start, &obs);
    let mut r = Vec::new();
    crate::solve::fitness::residuals(
        problem.rotation,
        problem.fitness,
        &refined.params,
        &obs,
        &mut r,
    );
    let cost = r.iter().map(|e| e * e).sum::<f64>();
    let at = PhaseInput {
        frames: p.frames,
        params: refined.params,
    };
    let g = scored.then(|| problem.score(&at, sets)).flatten();
    Some((cost, at.params, g))
}

/// The score's cluster-robust t statistic over clusters of [`CLUSTER_PHASES`]
/// consecutive phases, and their count (`None` with fewer than 3).
fn score_of(per: &[Refit]) -> Option<(f64, usize)> {
    let (mut sum, mut meat, mut gc, mut inside, mut nc) = (0.0, 0.0, 0.0, 0, 0usize);
    for g in per.iter().flatten().filter_map(|x| x.2) {
        sum += g;
        gc += g;
        inside += 1;
        if inside == CLUSTER_PHASES {
            meat += gc * gc;
            (gc, inside, nc) = (0.0, 0, nc + 1);
        }
    }
    if inside > 0 {
        meat += gc * gc;
        nc += 1;
    }
    (nc >= 3 && meat > 0.0).then(|| {
        let v = meat * nc as f64 / (nc as f64 - 1.0);
        (sum / v.sqrt(), nc)
    })
}

/// The test's statistic against its 95 % quantile at lag `l` (s): at most 1 is not
/// excluded; `None` without enough clusters.
fn quotient_at(problem: &Problem<'_>, l: f64, from: &[Vec<f64>]) -> Option<f64> {
    let usable: Vec<bool> = problem
        .frames
        .iter()
        .map(|f| posed_at(problem, f, l))
        .collect();
    score_of(&at_lag(problem, l, &usable, true, from)).map(|(t, nc)| t.abs() / t975(nc - 1))
}

/// The test runs on every this many lags of the scan's grid (the instrument's
/// trajectories and each phase's linearisation cost as much again as the refits).
pub const TEST_STRIDE: usize = 3;
/// Fine steps per test step where the test's set is refined.
pub const FINE_STEPS: usize = 8;

impl Grid {
    /// The cost's valleys ([`LagScan`]); `None` when the profile is flat.
    pub(super) fn valleys(&self) -> Option<LagScan> {
        let (lags, step) = (&self.lags, self.step);
        // The interpolation's own ripple (a frame on a tracker sample sees one sample's
        // noise, between two their average's, alternating from one grid point to the
        // next): smoothed out by the binomial [1 4 6 4 1]/16 (which cancels that
        // alternation exactly) before any valley is read; the ends keep the weights that
        // fall inside.
        let weights = [1.0, 4.0, 6.0, 4.0, 1.0];
        let costs: Vec<f64> = (0..self.costs.len())
            .map(|i| {
                let (mut sum, mut w) = (0.0, 0.0);
                for (k, wk) in weights.iter().enumerate() {
                    if let Some(c) = (i + k).checked_sub(2).and_then(|j| self.costs.get(j)) {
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
        let at_zero = costs[self.zero()].max(f64::MIN_POSITIVE);
        Some(LagScan {
            best_s: lags[best],
            alike_s: alike,
            chosen_s,
            step_s: step,
            frames_used: self.frames_used,
            profile: lags
                .iter()
                .zip(&costs)
                .map(|(&l, &c)| [l, c / at_zero])
                .collect(),
        })
    }

    /// Per phase, its refit at the grid lag nearest `l` (its own parameters where none).
    fn near(&self, problem: &Problem<'_>, l: f64) -> Vec<Vec<f64>> {
        let k =
            (((l - self.lags[0]) / self.step).round().max(0.0) as usize).min(self.lags.len() - 1);
        problem
            .phases
            .iter()
            .zip(&self.params[k])
            .map(|(p, q)| q.clone().unwrap_or_else(|| p.params.clone()))
            .collect()
    }

    /// The grid's index of lag 0.
    fn zero(&self) -> usize {
        self.lags.len() / 2
    }

    /// The score test ([`LagTest`]), on every [`TEST_STRIDE`]-th lag of the grid; `None` when no lag
    /// had enough clusters. The set's ends are refined to [`FINE_STEPS`] a test step
    /// between the last lag not excluded and the first excluded; a set no tested lag
    /// falls in is looked for the same way on either side of the least statistic (a lag
    /// the data fix to less than a test step, but not to its resolution).
    pub(super) fn test(&self, problem: &Problem<'_>) -> Option<LagTest> {
        let mut tested: Vec<(f64, f64)> = self
            .score
            .iter()
            .enumerate()
            .filter_map(|(i, s)| s.map(|(t, nc)| (self.lags[i], t.abs() / t975(nc - 1))))
            .collect();
        if tested.is_empty() {
            return None;
        }
        let (first, last) = (tested[0].0, tested[tested.len() - 1].0);
        // The test's own grid: every TEST_STRIDE-th lag of the scan's.
        let tstep = TEST_STRIDE as f64 * self.step;
        let fine = tstep / FINE_STEPS as f64;
        let between =
            |a: f64| -> Vec<f64> { (1..FINE_STEPS).map(|k| a + k as f64 * fine).collect() };
        let accepted = |v: &[(f64, f64)]| -> Vec<f64> {
            v.iter().filter(|x| x.1 <= 1.0).map(|x| x.0).collect()
        };
        let coarse = accepted(&tested);
        let extra: Vec<f64> = match (coarse.first(), coarse.last()) {
            (Some(&lo), Some(&hi)) => {
                let mut e = Vec::new();
                if lo > first {
                    e.extend(between(lo - tstep));
                }
                if hi < last {
                    e.extend(between(hi));
                }
                e
            }
            _ => {
                let best = tested
                    .iter()
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                    .map(|x| x.0)?;
                let mut e = Vec::new();
                if best > first {
                    e.extend(between(best - tstep));
                }
                if best < last {
                    e.extend(between(best));
                }
                e
            }
        };
        let refined: Vec<(f64, f64)> = extra
            .iter()
            .filter_map(|&l| quotient_at(problem, l, &self.near(problem, l)).map(|q| (l, q)))
            .collect();
        tested.extend(refined);
        tested.sort_by(|a, b| a.0.total_cmp(&b.0));
        let ok = accepted(&tested);
        let hull = ok.first().zip(ok.last()).map(|(&a, &b)| {
            // Widened to the next lag tested either way (a fine step where refined).
            let below = tested.iter().rev().find(|x| x.0 < a).map_or(a, |x| x.0);
            let above = tested.iter().find(|x| x.0 > b).map_or(b, |x| x.0);
            [below, above]
        });
        Some(LagTest {
            not_excluded_s: hull,
            open: [
                ok.first().is_some_and(|&a| a <= first + 1e-12),
                ok.last().is_some_and(|&b| b >= last - 1e-12),
            ],
            accepted: ok.len(),
            tested: tested.len(),
            clusters: self.score.iter().flatten().map(|s| s.1).min().unwrap_or(0),
            step_s: tstep,
            profile: tested.iter().map(|&(l, q)| [l, q]).collect(),
        })
    }

    /// Per phase of the problem, how far its rotation moves over the grid's lags within
    /// `within` (s): the mean of `ω ωᵀ` (rad², row-major; `ω` the left error rotation's
    /// vector, as a region's) from its rotation at the lag applied, `about` — the second
    /// moment of the error left by a lag anywhere in that interval, uniformly. The refitted rotations are
    /// smoothed along the grid first by the binomial [1 4 6 4 1]/16 (each lag's refit
    /// also re-draws which tracker samples its frames interpolate, noise the phase's own
    /// region already holds). `None` for a phase without a refit at lag 0, about `about`
    /// or within.
    pub(super) fn spread(
        &self,
        problem: &Problem<'_>,
        within: [f64; 2],
        about: f64,
    ) -> Vec<Option<[f64; 9]>> {
        let z = self.zero();
        let weights = [1.0, 4.0, 6.0, 4.0, 1.0];
        (0..problem.phases.len())
            .map(|p| {
                let r0 = breast_rotation(problem.rotation, self.params[z][p].as_ref()?);
                // Every refit as a rotation vector from lag 0's.
                let w: Vec<Option<nalgebra::Vector3<f64>>> = self
                    .params
                    .iter()
                    .map(|at| {
                        let r = breast_rotation(problem.rotation, at[p].as_ref()?);
                        Some(rotation_vector(&(r * r0.transpose())))
                    })
                    .collect();
                let smooth = |i: usize| -> Option<nalgebra::Vector3<f64>> {
                    let (mut sum, mut n) = (nalgebra::Vector3::zeros(), 0.0);
                    for (k, wk) in weights.iter().enumerate() {
                        if let Some(Some(v)) = (i + k).checked_sub(2).and_then(|j| w.get(j)) {
                            sum += *wk * v;
                            n += wk;
                        }
                    }
                    w[i].and((n > 0.0).then(|| sum / n))
                };
                // The smoothed rotation at `about`, between its two grid lags.
                let x =
                    ((about - self.lags[0]) / self.step).clamp(0.0, (self.lags.len() - 1) as f64);
                let i = (x.floor() as usize).min(self.lags.len() - 2);
                let f = x - i as f64;
                let origin = smooth(i)? * (1.0 - f) + smooth(i + 1)? * f;
                let mut m = Matrix3::<f64>::zeros();
                let mut count = 0;
                for i in 0..self.lags.len() {
                    let l = self.lags[i];
                    if l < within[0] - 1e-9 || l > within[1] + 1e-9 {
                        continue;
                    }
                    if let Some(v) = smooth(i) {
                        let d = v - origin;
                        m += d * d.transpose();
                        count += 1;
                    }
                }
                (count > 0).then(|| {
                    let m = m / count as f64;
                    std::array::from_fn(|k| m[(k / 3, k % 3)])
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::super::apply::{frame_inputs, solved_phases};
    use super::*;
    use crate::calibrate::{assign_identities, detect_frames, solve_phases, CalibrationConfig};

    /// The scan's score from the normal equations ([`Problem::score`]) against its
    /// definition, `Z̃ᵀ r` with `Z̃` from the phase's linearisation ([`Lin::reduced`]), on
    /// every phase at lags across the scan.
    #[test]
    fn the_score_is_the_reduced_instruments_product() {
        let ds = crate::bench::fixture(3);
        let cfg = CalibrationConfig::default();
        let dets = detect_frames(&ds, &cfg, &|| {}).expect("detections");
        let frames = assign_identities(&ds, &dets, cfg.detector).expect("identities");
        let phases = solve_phases(&ds, &frames, &cfg, &|| {});
        let inputs = frame_inputs(&ds, &frames);
        let (_, solved) = solved_phases(&phases);
        let problem = Problem::new(
            &ds.meta,
            &ds.poses,
            &inputs,
            solved,
            cfg.rotation,
            cfg.fitness,
        );
        let mut compared = 0;
        for l in [-0.3, -0.05, 0.0, 0.02, 0.25] {
            let usable: Vec<bool> = inputs.iter().map(|f| posed_at(&problem, f, l)).collect();
            let sets = point_sets(&problem, l, &usable, true, false);
            for p in &problem.phases {
                let (Some(g), Some(lin)) = (problem.score(p, &sets), problem.linearise(p, &sets))
                else {
                    continue;
                };
                let (_, zt) = lin.reduced();
                let want = (zt.transpose() * &lin.r)[(0, 0)];
                let scale = zt.norm() * lin.r.norm();
                assert!(
                    (g - want).abs() <= 1e-9 * scale.max(f64::MIN_POSITIVE),
                    "lag {l}: score {g} against {want} (scale {scale})"
                );
                compared += 1;
            }
        }
        assert!(compared >= 200, "only {compared} phases compared");
    }
}
