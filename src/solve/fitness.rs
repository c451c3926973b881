//! The per-phase residuals and fitness (docs/model.md, paper eq. 7–12, erratum E7).
//!
//! For a marker with bracket-frame point `Q` (see [`crate::geometry::bracket_point`])
//! and known breast-frame position `P_B`, the residual is
//! `e = R·Q + t0 − P_B = R·Q − b` with `b = P_B − t0` formed once in f64.
//! The `paper` fitness keeps the coordinate that must vanish on the marker's curve
//! plane (`e.y` on C1, the plane y = 0; `e.x` on C2, the plane x = 0): that is eq. 12
//! when `P_B` lies in its plane, as in Table 1. The `full` fitness keeps all three.

use nalgebra::{Matrix3, Vector3};

use crate::geometry::{breast_rotation, RotationMode};

/// Which residuals the fitness sums.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FitnessMode {
    /// Eq. 12 as printed: the zero coordinate of each marker (8 residuals).
    Paper,
    /// All three coordinates of every marker (24 residuals, erratum E7).
    Full,
}

impl FitnessMode {
    pub fn name(self) -> &'static str {
        match self {
            FitnessMode::Paper => "paper",
            FitnessMode::Full => "full",
        }
    }
}

/// One detected marker of one phase, ready for the solver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkerObservation {
    /// 1 for curve C1 (sequence I1), 2 for C2 (sequence I2).
    pub curve: u8,
    /// 0-based position along the curve.
    pub index: u8,
    /// `Q` in the bracket frame, mm.
    pub q: Vector3<f64>,
    /// `b = P_B − t0`, mm.
    pub b: Vector3<f64>,
}

impl MarkerObservation {
    /// Which residual components the fitness keeps for this marker.
    pub fn mask(&self, mode: FitnessMode) -> [bool; 3] {
        match (mode, self.curve) {
            (FitnessMode::Full, _) => [true, true, true],
            (FitnessMode::Paper, 1) => [false, true, false],
            (FitnessMode::Paper, _) => [true, false, false],
        }
    }
}

/// One residual component's weighted moments over a phase's markers, in the f32
/// layout the swarm (CPU and GPU) evaluates. With `w_i` the component's weights,
/// `q̄`, `b̄` their weighted means and `q' = q − q̄`, `b' = b_k − b̄`:
/// `Σ_i w_i (r·q_i − b_ik)² = r S' rᵀ − 2 r·t' + c' + W (r·q̄ − b̄)²` for any row `r`,
/// with `S' = Σ w q' q'ᵀ` (stored xx, xy, xz, yy, yz, zz), `t' = Σ w b' q'`,
/// `c' = Σ w b'²`, `W = Σ w`. Centring keeps the f32 cancellation to ~1e-4 mm².
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RowMoments {
    pub s: [f32; 6],
    pub t: [f32; 3],
    pub c: f32,
    pub qbar: [f32; 3],
    pub bbar: f32,
    pub wsum: f32,
}

/// A phase's fitness in the swarm's form: the moments of each residual component.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SwarmProblem {
    pub rows: [RowMoments; 3],
}

/// Forms the moments in f64 and stores them in f32.
pub fn swarm_problem(markers: &[MarkerObservation], mode: FitnessMode) -> SwarmProblem {
    let mut rows = [RowMoments::default(); 3];
    for (k, row) in rows.iter_mut().enumerate() {
        let used: Vec<&MarkerObservation> = markers.iter().filter(|m| m.mask(mode)[k]).collect();
        let w = used.len() as f64;
        if used.is_empty() {
            continue;
        }
        let qbar = used.iter().map(|m| m.q).sum::<Vector3<f64>>() / w;
        let bbar = used.iter().map(|m| m.b[k]).sum::<f64>() / w;
        let (mut s, mut t, mut c) = (Matrix3::zeros(), Vector3::zeros(), 0.0);
        for m in &used {
            let q = m.q - qbar;
            let bk = m.b[k] - bbar;
            s += q * q.transpose();
            t += q * bk;
            c += bk * bk;
        }
        *row = RowMoments {
            s: [
                s[(0, 0)],
                s[(0, 1)],
                s[(0, 2)],
                s[(1, 1)],
                s[(1, 2)],
                s[(2, 2)],
            ]
            .map(|x| x as f32),
            t: [t.x as f32, t.y as f32, t.z as f32],
            c: c as f32,
            qbar: [qbar.x as f32, qbar.y as f32, qbar.z as f32],
            bbar: bbar as f32,
            wsum: w as f32,
        };
    }
    SwarmProblem { rows }
}

/// `(sin x, cos x)` in f32 without branches, so that a loop over particles vectorises
/// and the GPU twin can do the same arithmetic: reduction by the nearest multiple of
/// π/2 (split in three parts, Cody–Waite), then the minimax polynomials of Cephes'
/// `sinf`/`cosf` (S. L. Moshier) on `[−π/4, π/4]`; absolute error below 1e-7 for the
/// swarm's arguments (|x| < 4).
#[inline(always)]
pub fn sincos_f32(x: f32) -> (f32, f32) {
    const TWO_OVER_PI: f32 = std::f32::consts::FRAC_2_PI;
    const PIO2_1: f32 = 1.570_312_5;
    const PIO2_2: f32 = 4.837_513e-4;
    const PIO2_3: f32 = 7.549_79e-8;
    let k = (x * TWO_OVER_PI).round_ties_even();
    let r = ((x - k * PIO2_1) - k * PIO2_2) - k * PIO2_3;
    let z = r * r;
    let sin_r = ((-1.951_529_6e-4 * z + 8.332_161e-3) * z - 1.666_665_5e-1) * z * r + r;
    let cos_r =
        ((2.443_315_7e-5 * z - 1.388_731_6e-3) * z + 4.166_664_6e-2) * z * z - 0.5 * z + 1.0;
    let q = (k as i32) & 3;
    let (s, c) = if q & 1 == 0 {
        (sin_r, cos_r)
    } else {
        (cos_r, sin_r)
    };
    let s = if q & 2 == 0 { s } else { -s };
    let c = if (q + 1) & 2 == 0 { c } else { -c };
    (s, c)
}

/// The quaternion `(w, a, b, c)` of eq. 3 (`paper`: not normalised) or of the rotation
/// vector (`unit`), in f32.
#[inline(always)]
pub fn quaternion_f32(mode: RotationMode, p: &[f32; 4]) -> [f32; 4] {
    match mode {
        RotationMode::Paper => {
            let (s, c) = sincos_f32(0.5 * p[0]);
            [c, p[1] * s, p[2] * s, p[3] * s]
        }
        RotationMode::Unit => {
            let theta = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            let (s, c) = sincos_f32(0.5 * theta);
            // sin(θ/2)/θ → 1/2 as θ → 0; below 1e-4 the next term is under f32's ulp.
            let k = if theta > 1e-4 { s / theta } else { 0.5 };
            [c, p[0] * k, p[1] * k, p[2] * k]
        }
    }
}

/// Eq. 2's rotation block, row-major, from a quaternion that need not be unit.
#[inline(always)]
fn matrix_f32(q: [f32; 4]) -> [f32; 9] {
    let [w, a, b, c] = q;
    [
        1.0 - 2.0 * (b * b + c * c),
        2.0 * (a * b - c * w),
        2.0 * (a * c + b * w),
        2.0 * (a * b + c * w),
        1.0 - 2.0 * (a * a + c * c),
        2.0 * (b * c - a * w),
        2.0 * (a * c - b * w),
        2.0 * (b * c + a * w),
        1.0 - 2.0 * (a * a + b * b),
    ]
}

/// Row-major 3×3 rotation block for swarm parameters, in f32 (the swarm's precision).
pub fn rotation_f32(mode: RotationMode, p: &[f32; 4]) -> [[f32; 3]; 3] {
    let m = matrix_f32(quaternion_f32(mode, p));
    [[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]]
}

/// One residual component's `Σ w e²` for rotation row `r` (see [`RowMoments`]); the
/// centred part, which is a sum of squares, is kept from going below 0 by rounding.
#[inline(always)]
fn row_fitness(r: [f32; 3], m: &RowMoments) -> f32 {
    let s = &m.s;
    let quad = r[0] * (r[0] * s[0] + 2.0 * (r[1] * s[1] + r[2] * s[2]))
        + r[1] * (r[1] * s[3] + 2.0 * r[2] * s[4])
        + r[2] * r[2] * s[5];
    let lin = r[0] * m.t[0] + r[1] * m.t[1] + r[2] * m.t[2];
    let centred = (quad - 2.0 * lin + m.c).max(0.0);
    let e = r[0] * m.qbar[0] + r[1] * m.qbar[1] + r[2] * m.qbar[2] - m.bbar;
    centred + m.wsum * e * e
}

#[inline(always)]
fn problem_fitness(m: &[f32; 9], p: &SwarmProblem) -> f32 {
    let f0 = row_fitness([m[0], m[1], m[2]], &p.rows[0]);
    let f1 = row_fitness([m[3], m[4], m[5]], &p.rows[1]);
    let f2 = row_fitness([m[6], m[7], m[8]], &p.rows[2]);
    (f0 + f1) + f2
}

/// The swarm's fitness in f32: `Σ w·e²` over the phase's markers, from its moments.
pub fn fitness_f32(mode: RotationMode, p: &[f32; 4], problem: &SwarmProblem) -> f32 {
    problem_fitness(&matrix_f32(quaternion_f32(mode, p)), problem)
}

/// Particles evaluated together by [`fitness_batch`].
pub const LANES: usize = 8;

/// [`fitness_f32`] of `LANES` particles at once, bit for bit the same arithmetic
/// (each lane runs the scalar sequence; the loop over lanes vectorises).
#[inline]
pub fn fitness_batch(
    mode: RotationMode,
    x: &[[f32; LANES]; 4],
    problem: &SwarmProblem,
) -> [f32; LANES] {
    let mut f = [0f32; LANES];
    for j in 0..LANES {
        let m = matrix_f32(quaternion_f32(mode, &[x[0][j], x[1][j], x[2][j], x[3][j]]));
        f[j] = problem_fitness(&m, problem);
    }
    f
}

/// Residual vector in f64 (the refinement's and the report's precision).
pub fn residuals(
    mode: RotationMode,
    fitness: FitnessMode,
    params: &[f64],
    markers: &[MarkerObservation],
    out: &mut Vec<f64>,
) {
    out.clear();
    let r = breast_rotation(mode, params);
    for m in markers {
        let e = r * m.q - m.b;
        for (k, keep) in m.mask(fitness).iter().enumerate() {
            if *keep {
                out.push(e[k]);
            }
        }
    }
}

/// `F = Σ f²` in f64.
pub fn fitness_f64(
    mode: RotationMode,
    fitness: FitnessMode,
    params: &[f64],
    markers: &[MarkerObservation],
) -> f64 {
    let mut r = Vec::with_capacity(markers.len() * 3);
    residuals(mode, fitness, params, markers, &mut r);
    r.iter().map(|e| e * e).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_rotation_matches_f64() {
        for mode in [RotationMode::Paper, RotationMode::Unit] {
            let p64 = [0.3, 0.5, 0.7, 0.2];
            let p32 = p64.map(|x| x as f32);
            let r32 = rotation_f32(mode, &p32);
            let r64 = breast_rotation(mode, &p64[..mode.dims()]);
            for i in 0..3 {
                for j in 0..3 {
                    assert!(
                        (r32[i][j] as f64 - r64[(i, j)]).abs() < 1e-6,
                        "{mode:?} {i}{j}"
                    );
                }
            }
        }
    }

    #[test]
    fn sincos_matches_libm() {
        let mut worst = 0.0f64;
        for i in -40000..=40000 {
            let x = i as f32 * 1e-4;
            let (s, c) = sincos_f32(x);
            let (es, ec) = (x as f64).sin_cos();
            worst = worst.max((s as f64 - es).abs()).max((c as f64 - ec).abs());
        }
        assert!(worst < 2e-7, "worst {worst}");
    }

    fn some_markers() -> Vec<MarkerObservation> {
        (0..8)
            .map(|i| MarkerObservation {
                curve: if i < 4 { 1 } else { 2 },
                index: (i % 4) as u8,
                q: Vector3::new(
                    10.0 + 3.0 * i as f64,
                    -120.0 + 3.0 * i as f64,
                    20.0 - i as f64,
                ),
                b: Vector3::new(80.0 - i as f64, -100.0 + 0.5 * i as f64, 11.0 + i as f64),
            })
            .collect()
    }

    #[test]
    fn moment_fitness_matches_direct_sum() {
        let markers = some_markers();
        for fmode in [FitnessMode::Full, FitnessMode::Paper] {
            let problem = swarm_problem(&markers, fmode);
            for mode in [RotationMode::Paper, RotationMode::Unit] {
                for k in 0..20 {
                    let p = [0.3 * k as f64 / 20.0, 0.2, 0.7 - 0.01 * k as f64, 0.4];
                    let direct = fitness_f64(mode, fmode, &p[..mode.dims()], &markers);
                    let p32 = p.map(|x| x as f32);
                    let f = fitness_f32(mode, &p32, &problem) as f64;
                    assert!(
                        (f - direct).abs() <= 1e-3 + 1e-5 * direct,
                        "{fmode:?} {mode:?} {k}: {f} vs {direct}"
                    );
                }
            }
        }
    }

    #[test]
    fn batch_equals_scalar_bit_for_bit() {
        let problem = swarm_problem(&some_markers(), FitnessMode::Full);
        for mode in [RotationMode::Paper, RotationMode::Unit] {
            let mut x = [[0f32; LANES]; 4];
            for j in 0..LANES {
                for d in 0..4 {
                    x[d][j] = 0.1 * (j as f32 + 1.0) * (d as f32 + 0.5);
                }
            }
            let batch = fitness_batch(mode, &x, &problem);
            for j in 0..LANES {
                let scalar = fitness_f32(mode, &[x[0][j], x[1][j], x[2][j], x[3][j]], &problem);
                assert_eq!(batch[j].to_bits(), scalar.to_bits(), "{mode:?} lane {j}");
            }
        }
    }

    #[test]
    fn paper_mask_keeps_plane_coordinate() {
        let m = MarkerObservation {
            curve: 1,
            index: 0,
            q: Vector3::zeros(),
            b: Vector3::zeros(),
        };
        assert_eq!(m.mask(FitnessMode::Paper), [false, true, false]);
        let m2 = MarkerObservation { curve: 2, ..m };
        assert_eq!(m2.mask(FitnessMode::Paper), [true, false, false]);
        assert_eq!(m2.mask(FitnessMode::Full), [true, true, true]);
    }
}
