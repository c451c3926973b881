//! How sure a calibration is (docs/estimation.md): each phase's rotation covariance,
//! each marker's residuals in the image and in the breast frame, and warnings where the
//! residuals show structure the model does not explain.
//!
//! Noise model. A residual component belongs to one marker of one frame, along one axis
//! of the breast frame. The tracker's error is one rigid motion per frame, shared by its
//! markers, and the robot's out-of-plane drift moves a whole frame; detection and the
//! tracker's rotation add what differs marker by marker. So the residual covariance is
//! `Σ = Σ_k σ_k² V_k`: one component per sequence and axis whose `V_k` is 1 between two
//! residuals of the same frame and axis (a frame-shared error), and an independent one
//! (`V = I`). Their variances are pooled over every phase by moment equations: with
//! `M = I − J(JᵀJ)⁻¹Jᵀ` a phase's residual projector, `E[rᵀ V_j r] = Σ_k σ_k² tr(V_j M V_k M)`
//! (components that come out negative are dropped and the rest solved again).
//!
//! Per phase. `Cov θ = P Σ Pᵀ` with `P = (JᵀJ)⁻¹Jᵀ`, plus the shared parameters'
//! covariance carried through `∂θ/∂s = −P ∂r/∂s`; mapped to the rotation's tangent
//! (`R(θ + δ) = exp(Gδ) R(θ)`) it is `Cov ω = G Cov θ Gᵀ` (rad²). The 1σ is
//! `√trace`, the 95 % region the ellipsoid `ωᵀ Cov⁻¹ ω ≤ 7.815` (χ² with 3 degrees of
//! freedom), its largest half-axis the bound printed.

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};
use serde::Serialize;

use crate::calibrate::frames::{observations, FrameMarkers, PhaseResult};
use crate::calibrate::stats::median;
use crate::geometry::{breast_rotation, describe_rotation, rotation_vector, RotationMode};
use crate::recording::Dataset;
use crate::solve::fitness::{residuals, FitnessMode, MarkerObservation};
use crate::stopwatch::stage;

#[path = "uncertainty_scatter.rs"]
mod scatter;
use scatter::{phase_scatter, scatter_warning};
pub use scatter::{PhaseScatter, SCATTER_MIN_PHASES, SCATTER_MIN_TRIPLES, SCATTER_WARN};

/// A phase whose residual RMS exceeds this many times the median phase's is an outlier.
pub const OUTLIER_RMS: f64 = 5.0;
/// χ²(3) at 0.95.
pub const CHI2_3_95: f64 = 7.814_728;
/// Consecutive phases per block of a marker residual's standard error: one second at 30
/// fps (the robot's drift against the breast is slow; shorter blocks would count one
/// drift as many independent errors).
pub const BLOCK_PHASES: usize = 30;
/// A marker's mean residual is structure when it is at least this many standard errors
/// from zero and at least [`STRUCTURE_PX`] in the image.
pub const STRUCTURE_SE: f64 = 4.0;
/// A marker's mean residual is judged only with at least this many blocks of
/// [`BLOCK_PHASES`] behind its standard error (five degrees of freedom: with three, one
/// cycle's worth, 4 "standard errors" happen by chance across sixteen marker axes).
pub const STRUCTURE_MIN_BLOCKS: usize = 6;
pub const STRUCTURE_PX: f64 = 0.25;

/// One phase's rotation uncertainty.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PhaseUncertainty {
    /// RMS angle error, degrees (`√trace Cov ω`).
    pub rotation_sigma_deg: f64,
    /// The largest half-axis of the 95 % ellipsoid, degrees.
    pub rotation_ci95_deg: f64,
    /// `Cov ω` (rad², row-major), ω the left error rotation's vector.
    pub rotation_cov_rad2: [f64; 9],
}

impl PhaseUncertainty {
    /// Whether a rotation lies inside the 95 % region around the solved one.
    pub fn contains(&self, solved: &Matrix3<f64>, other: &Matrix3<f64>) -> Option<bool> {
        inside(
            &Matrix3::from_row_slice(&self.rotation_cov_rad2),
            solved,
            other,
        )
    }
}

/// Whether `other` lies inside the 95 % region of covariance `cov` around `solved`.
pub fn inside(cov: &Matrix3<f64>, solved: &Matrix3<f64>, other: &Matrix3<f64>) -> Option<bool> {
    let w = rotation_vector(&(other * solved.transpose()));
    let inv = cov.try_inverse()?;
    Some((w.transpose() * inv * w)[(0, 0)] <= CHI2_3_95)
}

/// One noise component's variance.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NoiseComponent {
    /// `independent`, or `frame s1 x` (shared by a frame of sequence 1, breast x axis) …
    pub name: String,
    /// Standard deviation, mm.
    pub sigma_mm: f64,
}

/// One marker's residuals over the phases it was seen in.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MarkerResidual {
    pub curve: u8,
    pub index: u8,
    pub observations: usize,
    /// Detected minus predicted pixel (the known marker through the solved chain), px.
    pub mean_px: [f64; 2],
    pub std_px: [f64; 2],
    /// The mean's standard error from blocks of consecutive phases, px.
    pub mean_se_px: [f64; 2],
    /// `R·Q + t0 − P_B` in the breast frame, mm.
    pub mean_mm: [f64; 3],
    pub std_mm: [f64; 3],
    /// Slope of the depth (v) residual against the phase's rotation angle (px per
    /// degree) and its t statistic: a residual that follows the breathing.
    pub breathing_slope_px_per_deg: f64,
    pub breathing_t: f64,
    /// That slope times the range of the phases' angles: how far the depth residual
    /// swings over the breath, px.
    pub breathing_swing_px: f64,
}

/// A calibration's uncertainty.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Uncertainty {
    pub noise: Vec<NoiseComponent>,
    /// Per phase of the calibration (`None`: not solved); the regions carry
    /// [`Self::scatter`]'s extra covariance.
    pub phases: Vec<Option<PhaseUncertainty>>,
    /// How the phases scatter from one to the next against what their residuals claim,
    /// and the covariance the residuals cannot see (`None`: too few phases to tell).
    pub scatter: Option<PhaseScatter>,
    pub markers: Vec<MarkerResidual>,
    pub warnings: Vec<String>,
}

impl Uncertainty {
    /// The median over the solved phases of their 1σ and of their 95 % bound (degrees).
    pub fn medians_deg(&self) -> Option<(f64, f64)> {
        let of = |f: fn(&PhaseUncertainty) -> f64| -> Vec<f64> {
            self.phases.iter().flatten().map(f).collect()
        };
        median(&of(|p| p.rotation_sigma_deg)).zip(median(&of(|p| p.rotation_ci95_deg)))
    }
}

/// A residual component's origin: (frame index, axis, sequence).
type Origin = (usize, usize, u8);

/// A phase's residual origins, residuals and Jacobian.
type PhaseLin = (Vec<Origin>, DVector<f64>, DMatrix<f64>);

/// Per phase `∂θ/∂s` for the applied shared parameters, and their covariance.
pub type Linear<'a> = (&'a [Option<DMatrix<f64>>], &'a DMatrix<f64>);

/// What the shared parameters add to each phase's region.
#[derive(Debug, Clone, Copy)]
pub struct Shared<'a> {
    pub linear: Option<Linear<'a>>,
    /// Per phase, what a lag the recording cannot fix may do to its rotation (rad²,
    /// row-major, in `ω`; [`crate::calibrate::estimate::Estimated::lag_spread`]), carried
    /// as it is; empty for none.
    pub lag_spread: &'a [Option<[f64; 9]>],
}

/// Where each residual component of a phase comes from: (frame index, axis).
fn origins(frames: &[FrameMarkers], idx: [Option<usize>; 2], fitness: FitnessMode) -> Vec<Origin> {
    let mut out = Vec::new();
    for f in idx.iter().flatten() {
        let fm = &frames[*f];
        for m in fm.markers.iter().flatten() {
            let _ = m;
            let mask = MarkerObservation {
                curve: fm.sequence,
                index: 0,
                q: Vector3::zeros(),
                b: Vector3::zeros(),
            }
            .mask(fitness);
            for (axis, keep) in mask.iter().enumerate() {
                if *keep {
                    out.push((*f, axis, fm.sequence));
                }
            }
        }
    }
    out
}

/// The structure matrices of a phase: index 0 independent, 1 + 3(s−1) + axis frame-shared.
fn structures(orig: &[Origin]) -> Vec<DMatrix<f64>> {
    let m = orig.len();
    let mut v = vec![DMatrix::<f64>::identity(m, m)];
    for seq in 1..=2u8 {
        for axis in 0..3 {
            let mut a = DMatrix::<f64>::zeros(m, m);
            for i in 0..m {
                for j in 0..m {
                    let (fi, ai, si) = orig[i];
                    let (fj, aj, _) = orig[j];
                    if si == seq && fi == fj && ai == axis && aj == axis {
                        a[(i, j)] = 1.0;
                    }
                }
            }
            v.push(a);
        }
    }
    v
}

/// A phase's residuals and Jacobian at its solution.
fn phase_jacobian(
    mode: RotationMode,
    fitness: FitnessMode,
    params: &[f64],
    obs: &[MarkerObservation],
) -> Option<(DVector<f64>, DMatrix<f64>)> {
    let mut r0 = Vec::new();
    residuals(mode, fitness, params, obs, &mut r0);
    let m = r0.len();
    let d = params.len();
    if m <= d {
        return None;
    }
    let (mut rp, mut rm) = (Vec::new(), Vec::new());
    let h = 1e-6;
    let mut j = DMatrix::<f64>::zeros(m, d);
    for c in 0..d {
        let mut tp = params.to_vec();
        let mut tm = params.to_vec();
        tp[c] += h;
        tm[c] -= h;
        residuals(mode, fitness, &tp, obs, &mut rp);
        residuals(mode, fitness, &tm, obs, &mut rm);
        for i in 0..m {
            j[(i, c)] = (rp[i] - rm[i]) / (2.0 * h);
        }
    }
    Some((DVector::from_vec(r0), j))
}

/// `G = ∂ω/∂θ`: the rotation's tangent per parameter.
fn tangent(mode: RotationMode, params: &[f64]) -> Matrix3xN {
    let rot = |p: &[f64]| {
        let (_, _, rv) = describe_rotation(mode, p);
        breast_rotation(RotationMode::Unit, &rv)
    };
    let r0 = rot(params);
    let h = 1e-7;
    let d = params.len();
    let mut g = DMatrix::<f64>::zeros(3, d);
    for c in 0..d {
        let mut tp = params.to_vec();
        let mut tm = params.to_vec();
        tp[c] += h;
        tm[c] -= h;
        let wp = rotation_vector(&(rot(&tp) * r0.transpose()));
        let wm = rotation_vector(&(rot(&tm) * r0.transpose()));
        for k in 0..3 {
            g[(k, c)] = (wp[k] - wm[k]) / (2.0 * h);
        }
    }
    g
}

type Matrix3xN = DMatrix<f64>;

/// The noise components' variances pooled over the phases (see the module docs).
fn noise_variances(lins: &[PhaseLin]) -> Vec<f64> {
    let k = 7;
    let mut a = DMatrix::<f64>::zeros(k, k);
    let mut b = DVector::<f64>::zeros(k);
    for (orig, r, j) in lins {
        let m = r.len();
        let Some(inv) = (j.transpose() * j).try_inverse() else {
            continue;
        };
        let proj = DMatrix::<f64>::identity(m, m) - j * inv * j.transpose();
        moments(orig, r, &proj, &mut a, &mut b);
    }
    // Components with no data (a zero row) and negative ones are dropped in turn.
    let mut keep: Vec<bool> = (0..k).map(|i| a[(i, i)] > 0.0).collect();
    loop {
        let idx: Vec<usize> = (0..k).filter(|&i| keep[i]).collect();
        let n = idx.len();
        if n == 0 {
            return vec![0.0; k];
        }
        let mut aa = DMatrix::<f64>::zeros(n, n);
        let mut bb = DVector::<f64>::zeros(n);
        for (x, &i) in idx.iter().enumerate() {
            bb[x] = b[i];
            for (y, &jx) in idx.iter().enumerate() {
                aa[(x, y)] = a[(i, jx)];
            }
        }
        let sol = aa.lu().solve(&bb).unwrap_or_else(|| DVector::zeros(n));
        let mut out = vec![0.0; k];
        let mut neg = None;
        for (x, &i) in idx.iter().enumerate() {
            out[i] = sol[x];
            if sol[x] < 0.0 && neg.is_none_or(|(_, v)| sol[x] < v) {
                neg = Some((i, sol[x]));
            }
        }
        match neg {
            Some((i, _)) if n > 1 => keep[i] = false,
            _ => return out.into_iter().map(|v| v.max(0.0)).collect(),
        }
    }
}

/// One phase's terms of the moment equations, `b_j += rᵀ V_j r` and
/// `a_jk += tr(V_j M V_k M)`, without forming a `V_k`: a frame-shared `V_k` is
/// `Σ_g 1_g 1_gᵀ` over its groups `g` (one frame's residuals along one axis), so with
/// `S_gh = 1_gᵀ M 1_h`, `tr(V_j M V_k M) = Σ_{g∈j, h∈k} S_gh S_hg`; the independent
/// `V = I` is the same sum over single residuals. `O(m²)` a phase where the product
/// of `m × m` matrices was `O(m³)` for each of the 49 pairs; the same sums but for
/// rounding.
fn moments(
    orig: &[Origin],
    r: &DVector<f64>,
    proj: &DMatrix<f64>,
    a: &mut DMatrix<f64>,
    b: &mut DVector<f64>,
) {
    let m = r.len();
    // The groups (component, residual indices) of the frame-shared components.
    let mut groups: Vec<(usize, Vec<usize>)> = Vec::new();
    for (i, &(f, axis, seq)) in orig.iter().enumerate() {
        if !(1..=2).contains(&seq) {
            continue;
        }
        let comp = 1 + 3 * (seq as usize - 1) + axis;
        match groups
            .iter_mut()
            .find(|(c, idx)| *c == comp && orig[idx[0]].0 == f)
        {
            Some((_, idx)) => idx.push(i),
            None => groups.push((comp, vec![i])),
        }
    }
    // Per group: M's columns summed over the group (M 1_g) and its rows (1_gᵀ M, the
    // columns of Mᵀ).
    let column_sums = |mat: &DMatrix<f64>| -> Vec<DVector<f64>> {
        groups
            .iter()
            .map(|(_, idx)| {
                let mut sum = DVector::zeros(m);
                for &i in idx {
                    sum += mat.column(i);
                }
                sum
            })
            .collect()
    };
    let cols = column_sums(proj);
    let rows = column_sums(&proj.transpose());
    b[0] += r.dot(r);
    a[(0, 0)] += (0..m)
        .map(|i| (0..m).map(|l| proj[(i, l)] * proj[(l, i)]).sum::<f64>())
        .sum::<f64>();
    for (g, (cg, idx_g)) in groups.iter().enumerate() {
        let sum: f64 = idx_g.iter().map(|&i| r[i]).sum();
        b[*cg] += sum * sum;
        // tr(I·M V_k M) = tr(V_k M I M) = Σ_{h∈k} (1_hᵀ M)(M 1_h).
        let own = rows[g].dot(&cols[g]);
        a[(0, *cg)] += own;
        a[(*cg, 0)] += own;
        for (h, (ch, idx_h)) in groups.iter().enumerate() {
            let s_gh: f64 = idx_g.iter().map(|&i| cols[h][i]).sum();
            let s_hg: f64 = idx_h.iter().map(|&i| cols[g][i]).sum();
            a[(*cg, *ch)] += s_gh * s_hg;
        }
    }
}

/// The predicted pixel of a known breast-frame point through a frame's chain and the
/// phase's rotation: `itb⁻¹ · (Rᵀ (P − t0))`.
fn predicted_pixel(
    fm: &FrameMarkers,
    r: &Matrix3<f64>,
    t0: &Vector3<f64>,
    p: &Vector3<f64>,
) -> Option<[f64; 2]> {
    let q = r.transpose() * (p - t0);
    let inv = fm.image_to_bracket.try_inverse()?;
    let px = inv * nalgebra::Vector4::new(q.x, q.y, q.z, 1.0);
    Some([px.x, px.y])
}

/// `shared`: what the shared parameters add to the regions of `phases` (`None`:
/// nothing estimated).
pub fn uncertainty(
    ds: &Dataset,
    frames: &[FrameMarkers],
    phases: &[PhaseResult],
    mode: RotationMode,
    fitness: FitnessMode,
    shared: Option<Shared<'_>>,
) -> Uncertainty {
    let lins: Vec<Option<PhaseLin>> = stage("uncertainty: linearise", || {
        crate::par::map(phases, |p| {
            let s = p.solution.as_ref()?;
            let obs = observations(ds, frames, p.frames);
            let (r, j) = phase_jacobian(mode, fitness, &s.params, &obs)?;
            let orig = origins(frames, p.frames, fitness);
            (orig.len() == r.len()).then_some((orig, r, j))
        })
    });
    // Phases whose residuals are far above the rest (a marker misidentified, a ball lost
    // in a shadow) would set the noise model on their own: they are left out of it, and
    // named.
    let rms: Vec<Option<f64>> = lins
        .iter()
        .map(|l| {
            l.as_ref()
                .map(|(_, r, _)| (r.norm_squared() / r.len().max(1) as f64).sqrt())
        })
        .collect();
    let all: Vec<f64> = rms.iter().flatten().copied().collect();
    let limit = median(&all).map_or(f64::INFINITY, |m| OUTLIER_RMS * m);
    let outliers: Vec<usize> = (0..phases.len())
        .filter(|&i| rms[i].is_some_and(|r| r > limit))
        .collect();
    let flat: Vec<_> = lins
        .iter()
        .enumerate()
        .filter(|(i, _)| !outliers.contains(i))
        .filter_map(|(_, l)| l.clone())
        .collect();
    let var = stage("uncertainty: noise model", || noise_variances(&flat));
    let names = ["x", "y", "z"];
    let mut noise = vec![NoiseComponent {
        name: "independent".into(),
        sigma_mm: var[0].sqrt(),
    }];
    for seq in 1..=2 {
        for axis in 0..3 {
            noise.push(NoiseComponent {
                name: format!("frame s{seq} {}", names[axis]),
                sigma_mm: var[1 + 3 * (seq - 1) + axis].sqrt(),
            });
        }
    }
    let per_phase: Vec<Option<PhaseUncertainty>> = stage("uncertainty: regions", || {
        (0..phases.len())
            .map(|i| phase_region(phases, &lins, &var, mode, shared, i))
            .collect()
    });
    // What the residuals cannot see, from the phases' scatter, carried by every region.
    let scatter = phase_scatter(phases, &per_phase, mode, ds.meta.frames_per_cycle);
    let per_phase: Vec<Option<PhaseUncertainty>> = match &scatter {
        Some(sc) => {
            let extra = Matrix3::from_row_slice(&sc.extra_cov_rad2);
            per_phase
                .into_iter()
                .map(|r| region(Matrix3::from_row_slice(&r?.rotation_cov_rad2) + extra))
                .collect()
        }
        None => per_phase,
    };
    let markers = stage("uncertainty: marker residuals", || {
        marker_residuals(ds, frames, phases, mode)
    });
    let mut warnings = structure_warnings(&markers);
    if !outliers.is_empty() {
        let names: Vec<String> = outliers
            .iter()
            .take(8)
            .map(|&i| format!("cycle {} phase {}", phases[i].cycle, phases[i].phase))
            .collect();
        warnings.push(format!(
            "{} phases fit {OUTLIER_RMS}× worse than the median phase (a marker misidentified or lost?) and are left out of the noise model: {}{}",
            outliers.len(),
            names.join(", "),
            if outliers.len() > 8 { ", …" } else { "" }
        ));
    }
    warnings.extend(scatter.as_ref().and_then(scatter_warning));
    Uncertainty {
        noise,
        phases: per_phase,
        scatter,
        markers,
        warnings,
    }
}

/// Phase `i`'s region from its linearisation and the pooled noise variances `var`, with
/// what the shared parameters add.
fn phase_region(
    phases: &[PhaseResult],
    lins: &[Option<PhaseLin>],
    var: &[f64],
    mode: RotationMode,
    shared: Option<Shared<'_>>,
    i: usize,
) -> Option<PhaseUncertainty> {
    let s = phases[i].solution.as_ref()?;
    let (orig, _, j) = lins[i].as_ref()?;
    let v = structures(orig);
    let mut sigma = &v[0] * var[0];
    for (k, vk) in v.iter().enumerate().skip(1) {
        sigma += vk * var[k];
    }
    let inv = (j.transpose() * j).try_inverse()?;
    let pm = &inv * j.transpose();
    let mut cov = &pm * sigma * pm.transpose();
    if let Some((d, cs)) = shared.and_then(|sh| sh.linear) {
        if let Some(Some(dth)) = d.get(i) {
            cov += dth * cs * dth.transpose();
        }
    }
    let g = tangent(mode, &s.params);
    let mut cw = &g * cov * g.transpose();
    if let Some(Some(spread)) = shared.and_then(|sh| sh.lag_spread.get(i)) {
        cw += DMatrix::from_row_slice(3, 3, spread);
    }
    // A degenerate linearisation (the paper's rotation at θ ≈ 0 has no axis) gives no
    // interval rather than a NaN one.
    region(Matrix3::from_fn(|r, c| cw[(r, c)]))
}

/// A region from a covariance (`None` when it is not finite).
fn region(c3: Matrix3<f64>) -> Option<PhaseUncertainty> {
    if !c3.iter().all(|x| x.is_finite()) {
        return None;
    }
    let eig = c3.symmetric_eigenvalues();
    let lmax = eig.iter().copied().fold(0.0f64, f64::max);
    Some(PhaseUncertainty {
        rotation_sigma_deg: c3.trace().max(0.0).sqrt().to_degrees(),
        rotation_ci95_deg: (CHI2_3_95 * lmax).sqrt().to_degrees(),
        rotation_cov_rad2: std::array::from_fn(|k| c3[(k / 3, k % 3)]),
    })
}

/// Per marker: residuals in the image and the breast frame (see [`MarkerResidual`]).
fn marker_residuals(
    ds: &Dataset,
    frames: &[FrameMarkers],
    phases: &[PhaseResult],
    mode: RotationMode,
) -> Vec<MarkerResidual> {
    let t0 = Vector3::from(ds.meta.bracket_to_breast_translation_mm);
    // (curve, index) → per phase in order: (angle deg, du, dv, e mm)
    type Row = (f64, f64, f64, Vector3<f64>);
    let mut rows: std::collections::BTreeMap<(u8, u8), Vec<Row>> = Default::default();
    for p in phases {
        let Some(s) = &p.solution else { continue };
        let (theta, _, rv) = describe_rotation(mode, &s.params);
        let r = breast_rotation(RotationMode::Unit, &rv);
        let angle = if mode == RotationMode::Unit {
            theta
        } else {
            Vector3::from(rv).norm()
        };
        for f in p.frames.iter().flatten() {
            let fm = &frames[*f];
            let known = ds.meta.markers(fm.sequence);
            for (i, m) in fm.markers.iter().enumerate() {
                let (Some([u, v]), Some(b)) = (m, known.get(i)) else {
                    continue;
                };
                let pb = Vector3::from(*b);
                let q =
                    crate::geometry::bracket_point(&fm.image_to_bracket, &ds.meta.image, *u, *v);
                let e = r * q + t0 - pb;
                let Some([pu, pv]) = predicted_pixel(fm, &r, &t0, &pb) else {
                    continue;
                };
                rows.entry((fm.sequence, i as u8)).or_default().push((
                    angle.to_degrees(),
                    u - pu,
                    v - pv,
                    e,
                ));
            }
        }
    }
    rows.into_iter()
        .map(|((curve, index), list)| {
            let n = list.len().max(1) as f64;
            let mean = |f: &dyn Fn(&Row) -> f64| list.iter().map(f).sum::<f64>() / n;
            let std = |f: &dyn Fn(&Row) -> f64, m: f64| {
                (list.iter().map(|x| (f(x) - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt()
            };
            let fu = |x: &Row| x.1;
            let fv = |x: &Row| x.2;
            let (mu, mv) = (mean(&fu), mean(&fv));
            let se = |f: &dyn Fn(&Row) -> f64| -> f64 {
                let blocks: Vec<f64> = list
                    .chunks(BLOCK_PHASES)
                    .map(|c| c.iter().map(f).sum::<f64>() / c.len() as f64)
                    .collect();
                let nb = blocks.len() as f64;
                if nb < 2.0 {
                    return f64::INFINITY;
                }
                let bm = blocks.iter().sum::<f64>() / nb;
                (blocks.iter().map(|b| (b - bm).powi(2)).sum::<f64>() / (nb - 1.0) / nb).sqrt()
            };
            let me: [f64; 3] = std::array::from_fn(|k| mean(&|x: &Row| x.3[k]));
            let sd: [f64; 3] = std::array::from_fn(|k| std(&|x: &Row| x.3[k], me[k]));
            // Depth residual against the breathing angle.
            let ma = mean(&|x: &Row| x.0);
            let sxx: f64 = list.iter().map(|x| (x.0 - ma).powi(2)).sum();
            let sxy: f64 = list.iter().map(|x| (x.0 - ma) * (x.2 - mv)).sum();
            let slope = if sxx > 0.0 { sxy / sxx } else { 0.0 };
            let res: f64 = list
                .iter()
                .map(|x| (x.2 - mv - slope * (x.0 - ma)).powi(2))
                .sum::<f64>()
                / (n - 2.0).max(1.0);
            // Blocks of consecutive phases are not independent: the slope's error is
            // inflated by their count's share, as the mean's.
            let inflate = (BLOCK_PHASES as f64).sqrt();
            let (amin, amax) = list
                .iter()
                .fold((f64::MAX, f64::MIN), |(a, b), x| (a.min(x.0), b.max(x.0)));
            let t = if sxx > 0.0 && res > 0.0 {
                slope / ((res / sxx).sqrt() * inflate)
            } else {
                0.0
            };
            MarkerResidual {
                curve,
                index,
                observations: list.len(),
                mean_px: [mu, mv],
                std_px: [std(&fu, mu), std(&fv, mv)],
                mean_se_px: [se(&fu), se(&fv)],
                mean_mm: me,
                std_mm: sd,
                breathing_slope_px_per_deg: slope,
                breathing_t: t,
                breathing_swing_px: (slope * (amax - amin)).abs(),
            }
        })
        .collect()
}

/// Warnings for markers whose residuals show structure (see the module docs).
fn structure_warnings(markers: &[MarkerResidual]) -> Vec<String> {
    let mut out = Vec::new();
    for m in markers {
        let name = format!("marker {} of curve C{}", m.index + 1, m.curve);
        let [mu, mv] = m.mean_px;
        let [su, sv] = m.mean_se_px;
        let judged = m.observations >= STRUCTURE_MIN_BLOCKS * BLOCK_PHASES;
        for (what, mean, se) in [("depth (v)", mv, sv), ("lateral (u)", mu, su)] {
            if judged && mean.abs() >= STRUCTURE_PX && mean.abs() >= STRUCTURE_SE * se {
                out.push(format!(
                    "{name}: its {what} residual is {mean:+.2} px on average ({:.0} standard errors) — the model places it off in every frame: its position in dataset.json, its ball size, or a bias of the detector",
                    mean.abs() / se.max(1e-12)
                ));
            }
        }
        // Over the breathing: the depth residual's swing across the phases' angle range.
        if m.breathing_t.abs() >= STRUCTURE_SE && m.breathing_swing_px >= STRUCTURE_PX {
            out.push(format!(
                "{name}: its depth residual follows the breathing (it swings {:.2} px over the breath, {:+.2} px per degree of rotation, t = {:.1}) — an unmodelled motion, a lag, or a marker that slides on the skin",
                m.breathing_swing_px, m.breathing_slope_px_per_deg, m.breathing_t
            ));
        }
    }
    out
}

#[cfg(test)]
#[path = "uncertainty_tests.rs"]
mod tests;
