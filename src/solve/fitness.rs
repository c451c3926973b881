//! The per-phase residuals and fitness (SPEC §2, paper eq. 7–12, erratum E7).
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

/// A phase's markers in the f32 layout the swarm (CPU and GPU) evaluates.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SwarmMarker {
    pub q: [f32; 3],
    pub b: [f32; 3],
    /// 1.0 where the residual component counts, else 0.0.
    pub w: [f32; 3],
}

pub fn swarm_markers(markers: &[MarkerObservation], mode: FitnessMode) -> Vec<SwarmMarker> {
    markers
        .iter()
        .map(|m| {
            let mask = m.mask(mode);
            SwarmMarker {
                q: [m.q.x as f32, m.q.y as f32, m.q.z as f32],
                b: [m.b.x as f32, m.b.y as f32, m.b.z as f32],
                w: mask.map(|k| if k { 1.0 } else { 0.0 }),
            }
        })
        .collect()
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

/// One marker's contribution `Σ_k w_k e_k²`, added to `f` in the order k = 0, 1, 2.
#[inline(always)]
fn accumulate(f: f32, m: &[f32; 9], s: &SwarmMarker) -> f32 {
    let e0 = m[0] * s.q[0] + m[1] * s.q[1] + m[2] * s.q[2] - s.b[0];
    let e1 = m[3] * s.q[0] + m[4] * s.q[1] + m[5] * s.q[2] - s.b[1];
    let e2 = m[6] * s.q[0] + m[7] * s.q[1] + m[8] * s.q[2] - s.b[2];
    let f = f + s.w[0] * e0 * e0;
    let f = f + s.w[1] * e1 * e1;
    f + s.w[2] * e2 * e2
}

/// The swarm's fitness in f32: `Σ w·e²` over the phase's markers.
pub fn fitness_f32(mode: RotationMode, p: &[f32; 4], markers: &[SwarmMarker]) -> f32 {
    let m = matrix_f32(quaternion_f32(mode, p));
    markers.iter().fold(0.0, |f, s| accumulate(f, &m, s))
}

/// Particles evaluated together by [`fitness_batch`].
pub const LANES: usize = 8;

/// [`fitness_f32`] of `LANES` particles at once, bit for bit the same arithmetic
/// (each lane runs the scalar sequence; the loops over lanes vectorise).
#[inline]
pub fn fitness_batch(
    mode: RotationMode,
    x: &[[f32; LANES]; 4],
    markers: &[SwarmMarker],
) -> [f32; LANES] {
    let mut m = [[0f32; LANES]; 9];
    for j in 0..LANES {
        let r = matrix_f32(quaternion_f32(mode, &[x[0][j], x[1][j], x[2][j], x[3][j]]));
        for e in 0..9 {
            m[e][j] = r[e];
        }
    }
    let mut f = [0f32; LANES];
    for s in markers {
        for j in 0..LANES {
            let r = [
                m[0][j], m[1][j], m[2][j], m[3][j], m[4][j], m[5][j], m[6][j], m[7][j], m[8][j],
            ];
            f[j] = accumulate(f[j], &r, s);
        }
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

/// Breast-frame position of a bracket-frame point under a rotation block.
pub fn to_breast(r: &Matrix3<f64>, q: &Vector3<f64>, t0: [f64; 3]) -> Vector3<f64> {
    r * q + Vector3::new(t0[0], t0[1], t0[2])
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

    #[test]
    fn batch_equals_scalar_bit_for_bit() {
        let markers: Vec<SwarmMarker> = (0..8)
            .map(|i| SwarmMarker {
                q: [10.0 + i as f32, -120.0 + 3.0 * i as f32, 20.0],
                b: [80.0 - i as f32, -100.0, 11.0],
                w: if i < 4 {
                    [0.0, 1.0, 0.0]
                } else {
                    [1.0, 1.0, 1.0]
                },
            })
            .collect();
        for mode in [RotationMode::Paper, RotationMode::Unit] {
            let mut x = [[0f32; LANES]; 4];
            for j in 0..LANES {
                for d in 0..4 {
                    x[d][j] = 0.1 * (j as f32 + 1.0) * (d as f32 + 0.5);
                }
            }
            let batch = fitness_batch(mode, &x, &markers);
            for j in 0..LANES {
                let scalar = fitness_f32(mode, &[x[0][j], x[1][j], x[2][j], x[3][j]], &markers);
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
