//! The problem the shared parameters are fitted on ([`Problem`]): each frame's bracket
//! points at a trial offset and lag, the smooth trajectory the lag's instrument follows,
//! each phase's linearisation. [`super::fit`] iterates on it.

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
    pub(super) window: [f64; 2],
    /// Per frame, whether it has both trajectories over the whole lag range.
    pub(super) usable: Vec<bool>,
    /// The lag the fit starts from and searches ±[`LAG_BOUND_S`] around, s (beyond what
    /// dataset.json gives): 0, or where the wide scan found the cost's valley.
    pub(super) lag_centre: f64,
    /// Whether the lag is first scanned over ±[`WIDE_LAG_S`] ([`super::scan_lag`]):
    /// offline, where the whole recording is there; the live engine keeps ±[`LAG_BOUND_S`].
    pub wide_lag: bool,
}

/// One frame's bracket-frame marker points at one `(δ, L)`, and its probe's z axis
/// (the image plane's normal) in the bracket frame.
#[derive(Debug, Clone)]
pub(super) struct FramePoints {
    pub(super) points: Vec<Option<Vector3<f64>>>,
    pub(super) normal: Vector3<f64>,
}

/// Every frame's points (`None`: no pose there).
pub(super) type Points = Vec<Option<FramePoints>>;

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
pub(super) enum Trajectory {
    /// Interpolated between the two samples around `t − L` (the calibration's chain).
    Interpolated,
    /// On the instrument's smooth trajectory at `t − L + shift`, leaving out the two
    /// samples the interpolation at `t − L` uses.
    Instrument(f64),
}

/// The linearisation of one phase at the current point.
pub(super) struct Lin {
    pub(super) r: DVector<f64>,
    pub(super) j: DMatrix<f64>,
    /// Derivatives in the active shared parameters, and their instruments.
    pub(super) x: DMatrix<f64>,
    pub(super) z: DMatrix<f64>,
    /// `(JᵀJ)⁻¹Jᵀ`.
    pub(super) pinv: DMatrix<f64>,
    /// The rotation's parameters: the first rows of a step.
    pub(super) dims: usize,
}

impl Lin {
    /// `X̃` and `Z̃`: with the phase's own parameters projected out.
    pub(super) fn reduced(&self) -> (DMatrix<f64>, DMatrix<f64>) {
        (
            &self.x - &self.j * (&self.pinv * &self.x),
            &self.z - &self.j * (&self.pinv * &self.z),
        )
    }
}

/// The point sets a linearisation needs: the base, and per active parameter its
/// derivative's pair and its instrument's pair (the same pair for the offset).
pub(super) struct PointSets {
    pub(super) base: Points,
    pub(super) shifted: Vec<[(Points, Points, f64); 2]>,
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
            lag_centre: 0.0,
            wide_lag: false,
        };
        p.usable = crate::par::map(frames, |f| p.frame_usable(f));
        p
    }

    /// This problem with its lag searched around `centre` (the frames usable over that range).
    pub(super) fn recentred(&self, centre: f64) -> Problem<'a> {
        let mut p = Problem {
            meta: self.meta,
            poses: self.poses,
            frames: self.frames,
            phases: self.phases.clone(),
            rotation: self.rotation,
            fitness: self.fitness,
            window: self.window,
            usable: Vec::new(),
            lag_centre: centre,
            wide_lag: self.wide_lag,
        };
        p.usable = crate::par::map(self.frames, |f| p.frame_usable(f));
        p
    }

    pub(super) fn kv(&self) -> f64 {
        self.meta.image.mm_per_px[1]
    }

    pub(super) fn samples(&self, sequence: u8) -> &[PoseSample] {
        &self.poses[(sequence as usize).saturating_sub(1).min(1)]
    }

    pub(super) fn window_of(&self, sequence: u8) -> f64 {
        self.window[(sequence as usize).saturating_sub(1).min(1)]
    }

    /// Whether frame `f` has both trajectories over the whole lag range (checked every
    /// 12.5 ms of it: tracker samples are denser than that).
    pub(super) fn frame_usable(&self, f: &FrameInput) -> bool {
        let samples = self.samples(f.sequence);
        (0..=16).all(|i| {
            let lag = self.lag_centre - LAG_BOUND_S + 2.0 * LAG_BOUND_S * i as f64 / 16.0;
            let t = self.meta.tracker_time(f.timestamp_s) - lag;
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
    pub(super) fn frame_points(
        &self,
        f: &FrameInput,
        s: [f64; 2],
        how: Trajectory,
    ) -> Option<FramePoints> {
        let samples = self.samples(f.sequence);
        let t = self.meta.tracker_time(f.timestamp_s) - s[1];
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
        let itb = image_to_bracket(g, &pose, &self.meta.bracket);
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

    pub(super) fn points_at(&self, s: [f64; 2], used: &[bool], how: Trajectory) -> Points {
        let idx: Vec<usize> = (0..self.frames.len()).collect();
        crate::par::map(&idx, |&i| self.point_of(i, s, used, how))
    }

    /// [`Problem::points_at`] on this thread (a caller already on every core).
    pub(super) fn points_at_here(&self, s: [f64; 2], used: &[bool], how: Trajectory) -> Points {
        (0..self.frames.len())
            .map(|i| self.point_of(i, s, used, how))
            .collect()
    }

    fn point_of(
        &self,
        i: usize,
        s: [f64; 2],
        used: &[bool],
        how: Trajectory,
    ) -> Option<FramePoints> {
        used[i]
            .then(|| self.frame_points(&self.frames[i], s, how))
            .flatten()
    }

    /// A phase's observations from precomputed points (frames without are left out).
    pub(super) fn observations(&self, p: &PhaseInput, points: &Points) -> Vec<MarkerObservation> {
        let mut obs = Vec::with_capacity(Self::most_observations(p, points));
        self.each_observation(p, points, |o, _, _| obs.push(o));
        obs
    }

    /// [`Problem::observations`], and for each the index of its frame among the phase's
    /// and that frame's normal.
    pub(super) fn observations_with_frames(
        &self,
        p: &PhaseInput,
        points: &Points,
    ) -> (Vec<MarkerObservation>, Vec<(usize, Vector3<f64>)>) {
        let most = Self::most_observations(p, points);
        let (mut obs, mut which) = (Vec::with_capacity(most), Vec::with_capacity(most));
        self.each_observation(p, points, |o, k, normal| {
            obs.push(o);
            which.push((k, normal));
        });
        (obs, which)
    }

    /// At least as many observations as a phase has (every point of its frames).
    fn most_observations(p: &PhaseInput, points: &Points) -> usize {
        p.frames
            .iter()
            .flatten()
            .filter_map(|&f| points[f].as_ref())
            .map(|fp| fp.points.len())
            .sum()
    }

    /// Each observation of a phase, in order, with the index of its frame among the
    /// phase's and that frame's normal.
    fn each_observation(
        &self,
        p: &PhaseInput,
        points: &Points,
        mut each: impl FnMut(MarkerObservation, usize, Vector3<f64>),
    ) {
        let t0 = Vector3::from(self.meta.bracket_to_breast_translation_mm);
        for (k, f) in p.frames.iter().enumerate() {
            let Some(f) = f else { continue };
            let Some(fp) = &points[*f] else { continue };
            let known = self.meta.markers(self.frames[*f].sequence);
            for (i, q) in fp.points.iter().enumerate() {
                if let (Some(q), Some(b)) = (q, known.get(i)) {
                    let o = MarkerObservation {
                        curve: self.frames[*f].sequence,
                        index: i as u8,
                        q: *q,
                        b: Vector3::from(*b) - t0,
                    };
                    each(o, k, fp.normal);
                }
            }
        }
    }

    pub(super) fn cost(&self, phases: &[PhaseInput], points: &Points) -> (f64, usize) {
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

    pub(super) fn point_sets(&self, s: [f64; 2], act: &[usize], used: &[bool]) -> PointSets {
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

    /// A phase's residuals at its parameters on `base`, and their Jacobian in its own
    /// parameters ([`Problem::linearise`]); `None` with no more residuals than columns.
    fn jacobian(&self, p: &PhaseInput, base: &Points) -> Option<(Vec<f64>, DMatrix<f64>)> {
        let (obs, which) = self.observations_with_frames(p, base);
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
        Some((r0, j))
    }

    /// The derivative of a phase's residuals (`m` of them) along a pair of point sets
    /// `h` either side, by central difference; `None` when the pair's residuals are not
    /// `m` long.
    fn derivative<'v>(
        &self,
        p: &PhaseInput,
        (plus, minus, h): &(Points, Points, f64),
        m: usize,
        rp: &'v mut Vec<f64>,
        rm: &'v mut Vec<f64>,
    ) -> Option<impl Iterator<Item = f64> + 'v> {
        let op = self.observations(p, plus);
        let om = self.observations(p, minus);
        residuals(self.rotation, self.fitness, &p.params, &op, rp);
        residuals(self.rotation, self.fitness, &p.params, &om, rm);
        if rp.len() != m || rm.len() != m {
            return None;
        }
        let h = *h;
        Some(
            rp.iter()
                .zip(rm.iter())
                .map(move |(a, b)| (a - b) / (2.0 * h)),
        )
    }

    /// The instrumental-variables score `Z̃ᵀ r` of a phase for the instrument of the
    /// first shifted set (what [`Lin::reduced`] gives the scan), from the normal
    /// equations: `zᵀr − (Jᵀz)ᵀ (JᵀJ)⁻¹ Jᵀr`, the same quantity without the `cols × m`
    /// pseudo-inverse or the derivative's own columns, which the score does not use.
    pub(super) fn score(&self, p: &PhaseInput, sets: &PointSets) -> Option<f64> {
        let (r0, j) = self.jacobian(p, &sets.base)?;
        let (mut rp, mut rm) = (Vec::new(), Vec::new());
        let z: DVector<f64> = DVector::from_iterator(
            r0.len(),
            self.derivative(p, &sets.shifted.first()?[1], r0.len(), &mut rp, &mut rm)?,
        );
        let r = DVector::from_vec(r0);
        let a = j.tr_mul(&j).try_inverse()? * j.tr_mul(&r);
        Some(z.dot(&r) - j.tr_mul(&z).dot(&a))
    }

    /// A phase's linearisation. Its own parameters are the rotation's and, per frame, a
    /// shift of the frame's markers along its image plane's normal: the robot's drift out
    /// of the plane, which the chain (markers on the plane) cannot see and which would
    /// otherwise bias the shared parameters of a short recording (one drift for a whole
    /// cycle). Only the rotation's part of a step is kept.
    pub(super) fn linearise(&self, p: &PhaseInput, sets: &PointSets) -> Option<Lin> {
        let (r0, j) = self.jacobian(p, &sets.base)?;
        let m = r0.len();
        let d = p.params.len();
        let k = sets.shifted.len();
        let mut x = DMatrix::<f64>::zeros(m, k);
        let mut z = DMatrix::<f64>::zeros(m, k);
        let (mut rp, mut rm) = (Vec::new(), Vec::new());
        for (c, pairs) in sets.shifted.iter().enumerate() {
            for (which, pair) in pairs.iter().enumerate() {
                let target = if which == 0 { &mut x } else { &mut z };
                for (i, v) in self.derivative(p, pair, m, &mut rp, &mut rm)?.enumerate() {
                    target[(i, c)] = v;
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
