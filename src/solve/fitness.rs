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

/// Row-major 3×3 rotation block for swarm parameters, in f32 (the swarm's precision).
#[inline]
pub fn rotation_f32(mode: RotationMode, p: &[f32; 4]) -> [[f32; 3]; 3] {
    let (w, a, b, c) = match mode {
        RotationMode::Paper => {
            let (s, c) = (0.5 * p[0]).sin_cos();
            (c, p[1] * s, p[2] * s, p[3] * s)
        }
        RotationMode::Unit => {
            let theta = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            // sin(θ/2)/θ → 1/2 as θ → 0; below 1e-4 the Taylor term is under f32's ulp.
            let k = if theta > 1e-4 {
                (0.5 * theta).sin() / theta
            } else {
                0.5
            };
            ((0.5 * theta).cos(), p[0] * k, p[1] * k, p[2] * k)
        }
    };
    [
        [
            1.0 - 2.0 * (b * b + c * c),
            2.0 * (a * b - c * w),
            2.0 * (a * c + b * w),
        ],
        [
            2.0 * (a * b + c * w),
            1.0 - 2.0 * (a * a + c * c),
            2.0 * (b * c - a * w),
        ],
        [
            2.0 * (a * c - b * w),
            2.0 * (b * c + a * w),
            1.0 - 2.0 * (a * a + b * b),
        ],
    ]
}

/// The swarm's fitness in f32: `Σ w·e²` over the phase's markers.
#[inline]
pub fn fitness_f32(mode: RotationMode, p: &[f32; 4], markers: &[SwarmMarker]) -> f32 {
    let r = rotation_f32(mode, p);
    let mut f = 0.0f32;
    for m in markers {
        for (k, row) in r.iter().enumerate() {
            let e = row[0] * m.q[0] + row[1] * m.q[1] + row[2] * m.q[2] - m.b[k];
            f += m.w[k] * e * e;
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
