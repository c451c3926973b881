//! The fit behind [`super::estimate`]: the problem (each frame's points, the smooth
//! trajectory the lag's instrument follows, each phase's linearisation), the
//! instrumental-variables Newton iteration with its robust covariance, and each phase's
//! sensitivity to the shared parameters.

use nalgebra::{DMatrix, DVector, Vector3};

use super::*;
use crate::geometry::{bracket_point, image_to_bracket, RotationMode};
use crate::recording::{pose_at, DatasetMeta, PoseSample};
use crate::solve::fitness::{residuals, FitnessMode, MarkerObservation};

/// A recording's frames and solved phases, with what the chain needs.
#[derive(Debug)]
pub struct Problem<'a> {
    pub meta: &'a DatasetMeta,
    pub poses: &'a [Vec<PoseSample>; 2],
    pub frames: &'a [FrameInput],
    pub phases: Vec<PhaseInput>,
    pub rotation: RotationMode,
    pub fitness: FitnessMode,
    /// Each sequence's instrument half-window (s).
    window: [f64; 2],
    /// Per frame, whether it has both trajectories over the whole lag range.
    usable: Vec<bool>,
}

/// One frame's bracket-frame marker points at one `(δ, L)`, and its probe's z axis
/// (the image plane's normal) in the bracket frame.
#[derive(Debug, Clone)]
struct FramePoints {
    points: Vec<Option<Vector3<f64>>>,
    normal: Vector3<f64>,
}

/// Every frame's points (`None`: no pose there).
type Points = Vec<Option<FramePoints>>;

/// Student's t quantile (two-sided 95 %) for `dof` degrees of freedom: Cornish–Fisher
/// expansion about the normal's 1.959964 (within 1e-2 for dof ≥ 5).
pub fn t975(dof: usize) -> f64 {
    let z: f64 = 1.959_963_985;
    let n = dof.max(1) as f64;
    let z3 = z.powi(3);
    let z5 = z.powi(5);
    let z7 = z.powi(7);
    z + (z3 + z) / (4.0 * n)
        + (5.0 * z5 + 16.0 * z3 + 3.0 * z) / (96.0 * n * n)
        + (3.0 * z7 + 19.0 * z5 + 17.0 * z3 - 15.0 * z) / (384.0 * n * n * n)
}

/// The pose on a smooth trajectory through the tracker's samples at time `t`, leaving
/// out samples `skip` (the pair an interpolation at the instrument's own time uses): a
/// weighted quadratic regression (tricube weights over ± `window`) of the translations
/// and of the rotations relative to the sample nearest `t`; `None` with fewer than four
/// samples in the window or none on either side of `t`.
pub fn smooth_pose(
    samples: &[PoseSample],
    t: f64,
    window: f64,
    skip: [usize; 2],
) -> Option<crate::geometry::Pose> {
    use nalgebra::{Matrix3, UnitQuaternion};
    let lo = samples.partition_point(|p| p.timestamp_s < t - window);
    let hi = samples.partition_point(|p| p.timestamp_s <= t + window);
    let near: Vec<&PoseSample> = (lo..hi)
        .filter(|i| !skip.contains(i))
        .map(|i| &samples[i])
        .collect();
    let first = near.first()?;
    let last = near.last()?;
    if near.len() < 4 || first.timestamp_s > t || last.timestamp_s < t {
        return None;
    }
    let centre = near.iter().min_by(|a, b| {
        (a.timestamp_s - t)
            .abs()
            .total_cmp(&(b.timestamp_s - t).abs())
    })?;
    let r0 = centre.pose.rotation;
    let mut n = Matrix3::<f64>::zeros();
    let mut rhs = [Vector3::<f64>::zeros(); 6];
    for p in &near {
        let x = (p.timestamp_s - t) / window;
        let w = (1.0 - x.abs().powi(3)).max(0.0).powi(3);
        let basis = Vector3::new(1.0, x, x * x);
        n += w * basis * basis.transpose();
        let rho = (r0.inverse() * p.pose.rotation).scaled_axis();
        let tr = p.pose.translation;
        for c in 0..3 {
            rhs[c] += w * tr[c] * basis;
            rhs[3 + c] += w * rho[c] * basis;
        }
    }
    let inv = n.try_inverse()?;
    let at = |c: usize| (inv * rhs[c])[0];
    let pose = crate::geometry::Pose {
        rotation: r0 * UnitQuaternion::from_scaled_axis(Vector3::new(at(3), at(4), at(5))),
        translation: Vector3::new(at(0), at(1), at(2)),
    };
    pose.translation
        .iter()
        .all(|v| v.is_finite())
        .then_some(pose)
}

/// The two samples an interpolation at `t` uses.
fn bracket(samples: &[PoseSample], t: f64) -> [usize; 2] {
    let i = samples.partition_point(|p| p.timestamp_s < t);
    [i.saturating_sub(1), i]
}

/// How a frame's pose is taken.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Trajectory {
    /// Interpolated between the two samples around `t − L` (the calibration's chain).
    Interpolated,
    /// On the instrument's smooth trajectory at `t − L + shift`, leaving out the two
    /// samples the interpolation at `t − L` uses.
    Instrument(f64),
}

/// The linearisation of one phase at the current point.
struct Lin {
    r: DVector<f64>,
    j: DMatrix<f64>,
    /// Derivatives in the active shared parameters, and their instruments.
    x: DMatrix<f64>,
    z: DMatrix<f64>,
    /// `(JᵀJ)⁻¹Jᵀ`.
    pinv: DMatrix<f64>,
    /// The rotation's parameters: the first rows of a step.
    dims: usize,
}

impl Lin {
    /// `X̃` and `Z̃`: with the phase's own parameters projected out.
    fn reduced(&self) -> (DMatrix<f64>, DMatrix<f64>) {
        (
            &self.x - &self.j * (&self.pinv * &self.x),
            &self.z - &self.j * (&self.pinv * &self.z),
        )
    }
}

/// The point sets a linearisation needs: the base, and per active parameter its
/// derivative's pair and its instrument's pair (the same pair for the offset).
struct PointSets {
    base: Points,
    shifted: Vec<[(Points, Points, f64); 2]>,
}

impl<'a> Problem<'a> {
    pub fn new(
        meta: &'a DatasetMeta,
        poses: &'a [Vec<PoseSample>; 2],
        frames: &'a [FrameInput],
        phases: Vec<PhaseInput>,
        rotation: RotationMode,
        fitness: FitnessMode,
    ) -> Self {
        let window = std::array::from_fn(|i| {
            let mut gaps: Vec<f64> = poses[i]
                .windows(2)
                .map(|w| w[1].timestamp_s - w[0].timestamp_s)
                .collect();
            gaps.sort_by(f64::total_cmp);
            let median = gaps.get(gaps.len() / 2).copied().unwrap_or(0.0);
            SMOOTH_WINDOW_S.max(SMOOTH_SPACINGS * median)
        });
        let mut p = Problem {
            meta,
            poses,
            frames,
            phases,
            rotation,
            fitness,
            window,
            usable: Vec::new(),
        };
        p.usable = crate::par::map(frames, |f| p.frame_usable(f));
        p
    }

    fn kv(&self) -> f64 {
        self.meta.image.mm_per_px[1]
    }

    fn samples(&self, sequence: u8) -> &[PoseSample] {
        &self.poses[(sequence as usize).saturating_sub(1).min(1)]
    }

    fn window_of(&self, sequence: u8) -> f64 {
        self.window[(sequence as usize).saturating_sub(1).min(1)]
    }

    /// Whether frame `f` has both trajectories over the whole lag range (checked every
    /// 12.5 ms of it: tracker samples are denser than that).
    fn frame_usable(&self, f: &FrameInput) -> bool {
        let samples = self.samples(f.sequence);
        (0..=16).all(|i| {
            let lag = -LAG_BOUND_S + 2.0 * LAG_BOUND_S * i as f64 / 16.0;
            let t = f.timestamp_s - lag;
            pose_at(samples, t, self.meta.max_pose_gap_s).is_ok()
                && [-STEP_INSTRUMENT_S, STEP_INSTRUMENT_S].iter().all(|h| {
                    smooth_pose(
                        samples,
                        t + h,
                        self.window_of(f.sequence),
                        bracket(samples, t),
                    )
                    .is_some()
                })
        })
    }

    /// Bracket-frame points of a frame's markers under `(δ, L)`; `None` without a pose.
    fn frame_points(&self, f: &FrameInput, s: [f64; 2], how: Trajectory) -> Option<FramePoints> {
        let samples = self.samples(f.sequence);
        let t = f.timestamp_s - s[1];
        let pose = match how {
            Trajectory::Interpolated => pose_at(samples, t, self.meta.max_pose_gap_s).ok()?,
            Trajectory::Instrument(h) => smooth_pose(
                samples,
                t + h,
                self.window_of(f.sequence),
                bracket(samples, t),
            )?,
        };
        let g = &self.meta.image;
        let itb = image_to_bracket(g, &pose, self.meta.bracket_origin_in_tracker_mm);
        let dv = s[0] / self.kv();
        Some(FramePoints {
            points: f
                .markers
                .iter()
                .map(|m| m.map(|[u, v]| bracket_point(&itb, g, u, v + dv)))
                .collect(),
            normal: Vector3::new(itb[(0, 2)], itb[(1, 2)], itb[(2, 2)]),
        })
    }

    fn points_at(&self, s: [f64; 2], used: &[bool], how: Trajectory) -> Points {
        let idx: Vec<usize> = (0..self.frames.len()).collect();
        crate::par::map(&idx, |&i| {
            used[i]
                .then(|| self.frame_points(&self.frames[i], s, how))
                .flatten()
        })
    }

    /// A phase's observations from precomputed points (frames without are left out),
    /// and for each the index of its frame among the phase's and that frame's normal.
    fn observations(&self, p: &PhaseInput, points: &Points) -> Vec<MarkerObservation> {
        self.observations_with_frames(p, points).0
    }

    fn observations_with_frames(
        &self,
        p: &PhaseInput,
        points: &Points,
    ) -> (Vec<MarkerObservation>, Vec<(usize, Vector3<f64>)>) {
        let t0 = Vector3::from(self.meta.bracket_to_breast_translation_mm);
        let mut obs = Vec::new();
        let mut which = Vec::new();
        for (k, f) in p.frames.iter().enumerate() {
            let Some(f) = f else { continue };
            let Some(fp) = &points[*f] else { continue };
            let known = self.meta.markers(self.frames[*f].sequence);
            for (i, q) in fp.points.iter().enumerate() {
                if let (Some(q), Some(b)) = (q, known.get(i)) {
                    obs.push(MarkerObservation {
                        curve: self.frames[*f].sequence,
                        index: i as u8,
                        q: *q,
                        b: Vector3::from(*b) - t0,
                    });
                    which.push((k, fp.normal));
                }
            }
        }
        (obs, which)
    }

    fn cost(&self, phases: &[PhaseInput], points: &Points) -> (f64, usize) {
        let mut r = Vec::new();
        let (mut c, mut n) = (0.0, 0);
        for p in phases {
            let obs = self.observations(p, points);
            residuals(self.rotation, self.fitness, &p.params, &obs, &mut r);
            c += r.iter().map(|e| e * e).sum::<f64>();
            n += r.len();
        }
        (c, n)
    }

    fn point_sets(&self, s: [f64; 2], act: &[usize], used: &[bool]) -> PointSets {
        let base = self.points_at(s, used, Trajectory::Interpolated);
        let shifted = act
            .iter()
            .map(|&a| {
                let pair = |how: Trajectory, h: f64, shift_s: bool| {
                    let (mut sp, mut sm) = (s, s);
                    if shift_s {
                        sp[a] += h;
                        sm[a] -= h;
                    }
                    let (hp, hm) = match how {
                        Trajectory::Instrument(_) => {
                            (Trajectory::Instrument(-h), Trajectory::Instrument(h))
                        }
                        t => (t, t),
                    };
                    (
                        self.points_at(sp, used, hp),
                        self.points_at(sm, used, hm),
                        h,
                    )
                };
                if a == 0 {
                    let d = pair(Trajectory::Interpolated, STEP_OFFSET_MM, true);
                    let z = (d.0.clone(), d.1.clone(), d.2);
                    [d, z]
                } else {
                    [
                        pair(Trajectory::Interpolated, STEP_LAG_S, true),
                        // `r(L)` takes the pose at `t − L`: shifting the time by −h is +h in L.
                        pair(Trajectory::Instrument(0.0), STEP_INSTRUMENT_S, false),
                    ]
                }
            })
            .collect();
        PointSets { base, shifted }
    }

    /// A phase's linearisation. Its own parameters are the rotation's and, per frame, a
    /// shift of the frame's markers along its image plane's normal: the robot's drift out
    /// of the plane, which the chain (markers on the plane) cannot see and which would
    /// otherwise bias the shared parameters of a short recording (one drift for a whole
    /// cycle). Only the rotation's part of a step is kept.
    fn linearise(&self, p: &PhaseInput, sets: &PointSets) -> Option<Lin> {
        let (obs, which) = self.observations_with_frames(p, &sets.base);
        let mut r0 = Vec::new();
        residuals(self.rotation, self.fitness, &p.params, &obs, &mut r0);
        let m = r0.len();
        let d = p.params.len();
        let frames_in: Vec<usize> = {
            let mut v: Vec<usize> = which.iter().map(|w| w.0).collect();
            v.dedup();
            v
        };
        let cols = d + frames_in.len();
        if m <= cols {
            return None;
        }
        let (mut rp, mut rm) = (Vec::new(), Vec::new());
        let mut j = DMatrix::<f64>::zeros(m, cols);
        for c in 0..d {
            let mut tp = p.params.clone();
            let mut tm = p.params.clone();
            tp[c] += STEP_PARAM;
            tm[c] -= STEP_PARAM;
            residuals(self.rotation, self.fitness, &tp, &obs, &mut rp);
            residuals(self.rotation, self.fitness, &tm, &obs, &mut rm);
            for i in 0..m {
                j[(i, c)] = (rp[i] - rm[i]) / (2.0 * STEP_PARAM);
            }
        }
        // The drift columns: `∂e/∂z = R · normal` on each kept component of that frame.
        let rot = crate::geometry::breast_rotation(self.rotation, &p.params);
        let mut row = 0;
        for (o, (k, normal)) in obs.iter().zip(&which) {
            let de = rot * normal;
            let col = d + frames_in.iter().position(|f| f == k).unwrap_or(0);
            for (axis, keep) in o.mask(self.fitness).iter().enumerate() {
                if *keep {
                    j[(row, col)] = de[axis];
                    row += 1;
                }
            }
        }
        let k = sets.shifted.len();
        let mut x = DMatrix::<f64>::zeros(m, k);
        let mut z = DMatrix::<f64>::zeros(m, k);
        for (c, pairs) in sets.shifted.iter().enumerate() {
            for (which, (plus, minus, h)) in pairs.iter().enumerate() {
                let op = self.observations(p, plus);
                let om = self.observations(p, minus);
                residuals(self.rotation, self.fitness, &p.params, &op, &mut rp);
                residuals(self.rotation, self.fitness, &p.params, &om, &mut rm);
                if rp.len() != m || rm.len() != m {
                    return None;
                }
                let target = if which == 0 { &mut x } else { &mut z };
                for i in 0..m {
                    target[(i, c)] = (rp[i] - rm[i]) / (2.0 * h);
                }
            }
        }
        let inv = (j.transpose() * &j).try_inverse()?;
        let pinv = inv * j.transpose();
        Some(Lin {
            r: DVector::from_vec(r0),
            j,
            x,
            z,
            pinv,
            dims: d,
        })
    }
}

/// The result of one fit.
#[derive(Debug, Clone)]
pub struct Fit {
    pub s: [f64; 2],
    /// Which parameters were fitted (the covariance's rows, offset first).
    pub active: [bool; 2],
    /// Per phase of the problem, its fitted parameters (`None`: left out of the fit).
    pub params: Vec<Option<Vec<f64>>>,
    /// Covariance of the active parameters (offset first), robust, and its clusters.
    pub cov: Option<DMatrix<f64>>,
    pub clusters: usize,
    pub iterations: usize,
    pub converged: bool,
    pub at_bound: [bool; 2],
    pub rms_before: f64,
    pub rms_after: f64,
    pub phases_used: usize,
    pub frames_used: usize,
}

pub(super) fn bounds(meta: &DatasetMeta) -> [[f64; 2]; 2] {
    let r = OFFSET_BOUND_RADII * meta.ball_radius_mm;
    [[-r, r], [-LAG_BOUND_S, LAG_BOUND_S]]
}

/// Fits the `active` shared parameters (0 offset, 1 lag) from `(0, 0)`.
pub fn fit(problem: &Problem<'_>, active: [bool; 2]) -> Fit {
    let act: Vec<usize> = (0..2).filter(|&a| active[a]).collect();
    let usable = &problem.usable;
    // Phases on usable frames only, so that every residual vector keeps its length.
    let mut index = Vec::new();
    let mut phases: Vec<PhaseInput> = Vec::new();
    for (i, p) in problem.phases.iter().enumerate() {
        let frames = p.frames.map(|f| f.filter(|&i| usable[i]));
        if frames.iter().any(Option::is_some) {
            index.push(i);
            phases.push(PhaseInput {
                frames,
                params: p.params.clone(),
            });
        }
    }
    let frames_used = usable.iter().filter(|&&u| u).count();
    let bnd = bounds(problem.meta);
    let mut s = [0.0, 0.0];
    let (c0, n0) = problem.cost(
        &phases,
        &problem.points_at(s, usable, Trajectory::Interpolated),
    );
    let rms_before = (c0 / n0.max(1) as f64).sqrt();
    let mut iterations = 0;
    let mut converged = act.is_empty();
    let mut at_bound = [false; 2];
    let k = act.len();
    let mut cov = None;
    let mut clusters = 0;
    let mut damping = 1.0;
    let mut last_step: Option<DVector<f64>> = None;
    loop {
        let sets = problem.point_sets(s, &act, usable);
        let lins: Vec<Option<Lin>> = crate::par::map(&phases, |p| problem.linearise(p, &sets));
        let mut m = DMatrix::<f64>::zeros(k, k);
        let mut g = DVector::<f64>::zeros(k);
        let mut meat = DMatrix::<f64>::zeros(k, k);
        let mut gc = DVector::<f64>::zeros(k);
        let (mut in_cluster, mut nc) = (0, 0);
        for l in lins.iter().flatten() {
            let (xt, zt) = l.reduced();
            m += zt.transpose() * &xt;
            let gp = zt.transpose() * &l.r;
            g += &gp;
            gc += gp;
            in_cluster += 1;
            if in_cluster == CLUSTER_PHASES {
                meat += &gc * gc.transpose();
                gc.fill(0.0);
                in_cluster = 0;
                nc += 1;
            }
        }
        if in_cluster > 0 {
            meat += &gc * gc.transpose();
            nc += 1;
        }
        let minv = (k > 0).then(|| m.clone().try_inverse()).flatten();
        // Hopeless: near its fixed point (the last step well inside its interval) a
        // parameter whose interval is still over twice its resolution cannot come out
        // identified; the fit stops there.
        let hopeless = match (&minv, &last_step) {
            (Some(mi), Some(prev)) if iterations >= 2 && nc >= 2 => {
                let c = mi * &meat * mi.transpose() * (nc as f64 / (nc as f64 - 1.0));
                let q = t975(nc - 1);
                act.iter().enumerate().any(|(i, &ai)| {
                    let hw = q * c[(i, i)].max(0.0).sqrt();
                    let res = if ai == 0 {
                        OFFSET_RESOLUTION_MM
                    } else {
                        LAG_RESOLUTION_FRAMES / problem.meta.fps
                    };
                    hw > 2.0 * res && prev[i].abs() < 0.25 * hw
                })
            }
            _ => false,
        };
        if converged || hopeless || iterations >= MAX_ITERATIONS || minv.is_none() {
            // The covariance at the point reached.
            if let (Some(mi), true) = (minv, nc >= 2) {
                let scale = nc as f64 / (nc as f64 - 1.0);
                cov = Some(&mi * meat * mi.transpose() * scale);
                clusters = nc;
            }
            break;
        }
        let Some(mi) = minv else { break };
        iterations += 1;
        let mut step = -(&mi * &g);
        // A trust region: a step along a nearly flat direction is cut to size.
        let limits: Vec<f64> = act
            .iter()
            .map(|&ai| {
                if ai == 0 {
                    MAX_STEP_RADII * problem.meta.ball_radius_mm
                } else {
                    MAX_STEP_LAG_S
                }
            })
            .collect();
        let over = (0..k)
            .map(|c| step[c].abs() / limits[c])
            .fold(1.0f64, f64::max);
        step /= over;
        // The score is piecewise smooth (an interpolation's slope changes at each tracker
        // sample): a step that turns back is halved, and so are the later ones.
        if let Some(prev) = &last_step {
            if step.dot(prev) < 0.0 {
                damping *= 0.5;
            }
        }
        step *= damping;
        last_step = Some(step.clone());
        let mut next = s;
        for (c, &ai) in act.iter().enumerate() {
            let v = s[ai] + step[c];
            next[ai] = v.clamp(bnd[ai][0], bnd[ai][1]);
            at_bound[ai] = next[ai] != v;
        }
        let ds = DVector::from_iterator(k, act.iter().map(|&ai| next[ai] - s[ai]));
        // Variable projection: each phase's rotation follows the linear prediction, then
        // is refined at the new point by the solver's own least squares (a prediction
        // through a poorly conditioned phase cannot run away).
        let moved = problem.points_at(next, usable, Trajectory::Interpolated);
        let updated: Vec<Vec<f64>> =
            crate::par::map(&phases.iter().zip(&lins).collect::<Vec<_>>(), |(p, l)| {
                let mut start = p.params.clone();
                if let Some(l) = l {
                    let dth = -(&l.pinv * (&l.r + &l.x * &ds));
                    for (x, d) in start.iter_mut().zip(dth.iter().take(l.dims)) {
                        *x += d;
                    }
                }
                let obs = problem.observations(p, &moved);
                let cost = |q: &[f64]| {
                    let mut r = Vec::new();
                    residuals(problem.rotation, problem.fitness, q, &obs, &mut r);
                    r.iter().map(|e| e * e).sum::<f64>()
                };
                // From the prediction or, if that is worse, from where the phase was.
                let from = if cost(&start) <= cost(&p.params) {
                    start
                } else {
                    p.params.clone()
                };
                crate::solve::refine::refine(problem.rotation, problem.fitness, &from, &obs).params
            });
        for (p, q) in phases.iter_mut().zip(updated) {
            p.params = q;
        }
        // Converged at a thousandth of what would identify each parameter.
        let small = act.iter().all(|&ai| {
            let tol = 1e-3
                * if ai == 0 {
                    OFFSET_RESOLUTION_MM
                } else {
                    LAG_RESOLUTION_FRAMES / problem.meta.fps
                };
            (next[ai] - s[ai]).abs() < tol
        });
        s = next;
        if small || at_bound.iter().any(|&b| b) {
            converged = small;
            if !small {
                // Stuck at a bound: one more linearisation gives its covariance.
                converged = true;
            }
        }
    }
    let (c1, n1) = problem.cost(
        &phases,
        &problem.points_at(s, usable, Trajectory::Interpolated),
    );
    let mut params = vec![None; problem.phases.len()];
    for (&i, p) in index.iter().zip(&phases) {
        params[i] = Some(p.params.clone());
    }
    Fit {
        s,
        active,
        params,
        cov,
        clusters,
        iterations,
        converged: converged && !at_bound.iter().any(|&b| b),
        at_bound,
        rms_before,
        rms_after: (c1 / n1.max(1) as f64).sqrt(),
        phases_used: phases.len(),
        frames_used,
    }
}

/// Per phase of the problem (its `params` as they are now), how its parameters move
/// with the `active` shared ones at `s`: `∂θ/∂s = −(JᵀJ)⁻¹Jᵀ Z`, with the lag's
/// instrument for its derivative; `None` for a phase without every frame usable.
pub fn sensitivities(
    problem: &Problem<'_>,
    s: [f64; 2],
    active: [bool; 2],
) -> Vec<Option<DMatrix<f64>>> {
    let act: Vec<usize> = (0..2).filter(|&a| active[a]).collect();
    if act.is_empty() {
        return vec![None; problem.phases.len()];
    }
    let usable = &problem.usable;
    let sets = problem.point_sets(s, &act, usable);
    crate::par::map(&problem.phases, |p| {
        if p.frames.iter().flatten().any(|&f| !usable[f]) {
            return None;
        }
        let l = problem.linearise(p, &sets)?;
        Some(-(&l.pinv * &l.z).rows(0, l.dims).into_owned())
    })
}
