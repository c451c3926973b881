//! The simulated 4-D phantom's motion: the breast frame's breathing rotation, the
//! robot-held probe that follows each curve plane, and the tracker that watches it.
//!
//! Breast rotation at cycle `c`, phase fraction `φ ∈ [0, 1)`:
//! `R_c(φ) = exp(A_c · w(φ) · k_c) · R_rest`, with the Lujan-style waveform
//! `w(φ) = sin⁴(π φ)` (a long end-exhale dwell, peak inhale at φ = ½), a per-cycle
//! amplitude `A_c = A (1 + σ_A n_c)` and axis `k_c` tilted from `k` by a small random
//! angle: breath-to-breath variation. Both sequences of a cycle see the same breath
//! (amplitude and axis: the truth has one rotation per cycle and phase); how much one
//! breath differs from the next is what the cross-cycle protocol measures. Irregular
//! breaths ([`MotionConfig::irregular`]) also differ in length, each curve's its own, and
//! the truth then has every frame's rotation.

use nalgebra::{Matrix4, Rotation3, UnitQuaternion, Vector3};

use crate::geometry::{ImageMap, Pose};
use crate::recording::DatasetMeta;
use crate::rng::SplitMix64;

/// How faithful the simulation is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Fidelity {
    /// No tracker noise, markers exactly in the image plane, tracker synchronised with
    /// the frame grabber: the chain is exact.
    Ideal,
    /// Tracker noise at the tracker's own rate, frame-clock jitter, and a little
    /// out-of-plane drift within the beam thickness that the model cannot see.
    Realistic,
}

/// The phantom's motion parameters. Defaults are documented in the README.
#[derive(Debug, Clone, PartialEq)]
pub struct MotionConfig {
    /// Rest rotation of M relative to M' (rotation vector, rad): the paper's B
    /// (7.2° about (0.052, 0.044, 0.011) normalised), so that the paper's first-octant
    /// parametrisation can represent the truth.
    pub rest_rotation: [f64; 3],
    /// Breathing rotation amplitude A (rad) and axis k.
    pub breath_amplitude_rad: f64,
    pub breath_axis: [f64; 3],
    /// Relative RMS of A from breath to breath.
    pub amplitude_variation: f64,
    /// RMS tilt of the breathing axis from breath to breath (rad).
    pub axis_variation_rad: f64,
    /// Irregular breaths: each breath of each curve lasts `frames_per_cycle / fps` times a
    /// factor drawn uniformly within ±this (0: every breath lasts exactly that).
    pub period_spread: f64,
    /// …and its amplitude is `A` times a factor drawn uniformly within ±this (0: the
    /// normal `amplitude_variation` instead).
    pub amplitude_spread: f64,
    /// Tracker rate (Hz): NDI Polaris Spectra's 60 Hz.
    pub tracker_hz: f64,
    /// Tracker position noise, RMS over the three axes (mm): Polaris Spectra's 0.25 mm.
    pub tracker_noise_mm: f64,
    /// Tracker orientation noise, RMS over the three axes (rad).
    pub tracker_rot_noise_rad: f64,
    /// Frame-clock jitter, RMS (s).
    pub frame_jitter_s: f64,
    /// In-plane robot wobble: translation amplitude (mm) and rotation amplitude (rad).
    pub wobble_mm: f64,
    pub wobble_rad: f64,
    /// Out-of-plane drift amplitude (mm) and tilt amplitude (rad), realistic only.
    pub drift_mm: f64,
    pub drift_rad: f64,
    /// The robot sweeping the probe along the curve (in-plane, along the image's u axis):
    /// amplitude (mm) and frequency (Hz); 0 mm: no sweep.
    pub sweep_mm: f64,
    pub sweep_hz: f64,
    /// The skin sliding under a probe that rests on the breast, with the breath: in-plane
    /// translation along the image's u axis (mm) and rotation about the beam's normal
    /// (rad) at the breath's peak, following its waveform (0: none).
    pub slide_mm: f64,
    pub slide_rad: f64,
}

impl MotionConfig {
    /// Breaths as patients breathe: each lasts 75–125 % of the nominal period and reaches
    /// 85–115 % of the nominal amplitude.
    pub fn irregular(mut self) -> Self {
        self.period_spread = 0.25;
        self.amplitude_spread = 0.15;
        self
    }

    /// Whether breaths differ in length or are drawn within a spread (the truth then has
    /// every frame's rotation).
    pub fn is_irregular(&self) -> bool {
        self.period_spread > 0.0 || self.amplitude_spread > 0.0
    }
}

impl Default for MotionConfig {
    fn default() -> Self {
        let b = Vector3::new(0.052, 0.044, 0.011).normalize() * 7.2f64.to_radians();
        MotionConfig {
            rest_rotation: [b.x, b.y, b.z],
            breath_amplitude_rad: 1.5f64.to_radians(),
            breath_axis: [1.0, 0.25, 0.1],
            amplitude_variation: 0.03,
            axis_variation_rad: 1.0f64.to_radians(),
            period_spread: 0.0,
            amplitude_spread: 0.0,
            tracker_hz: 60.0,
            tracker_noise_mm: 0.25,
            tracker_rot_noise_rad: 0.05f64.to_radians(),
            frame_jitter_s: 0.5e-3,
            wobble_mm: 0.8,
            wobble_rad: 0.8f64.to_radians(),
            drift_mm: 0.15,
            drift_rad: 0.1f64.to_radians(),
            sweep_mm: 0.0,
            sweep_hz: 0.4,
            slide_mm: 0.0,
            slide_rad: 0.0,
        }
    }
}

/// One breath's parameters.
#[derive(Debug, Clone, Copy)]
struct Breath {
    amplitude: f64,
    axis: Vector3<f64>,
}

/// Sum of two sinusoids with random phases: a smooth, bounded wander in `[-1, 1]`.
#[derive(Debug, Clone, Copy)]
struct Wander {
    f: [f64; 2],
    phase: [f64; 2],
}

impl Wander {
    fn new(rng: &mut SplitMix64, base_hz: f64) -> Self {
        Wander {
            f: [
                base_hz * (0.8 + 0.4 * rng.uniform()),
                base_hz * (2.1 + 0.6 * rng.uniform()),
            ],
            phase: [
                rng.uniform() * std::f64::consts::TAU,
                rng.uniform() * std::f64::consts::TAU,
            ],
        }
    }

    fn at(&self, t: f64) -> f64 {
        let tau = std::f64::consts::TAU;
        0.7 * (tau * self.f[0] * t + self.phase[0]).sin()
            + 0.3 * (tau * self.f[1] * t + self.phase[1]).sin()
    }
}

/// The probe's nominal placement in the breast frame for one curve.
#[derive(Debug, Clone, Copy)]
struct Placement {
    /// Probe axes in M (columns) and origin in M. For a probe calibration's matrix these
    /// are the image frame's (u along −x, v along y, as eq. 6's probe), and `body` places
    /// the tracked body against them.
    axes: Rotation3<f64>,
    origin: Vector3<f64>,
    wander: [Wander; 6],
    /// The tracked probe body in the image frame above, for an [`ImageMap::Matrix`] rig.
    body: Option<Pose>,
}

/// The whole motion of one simulated acquisition.
#[derive(Debug, Clone)]
pub struct Motion {
    pub config: MotionConfig,
    pub fidelity: Fidelity,
    pub meta: DatasetMeta,
    breaths: Vec<Breath>,
    /// Per curve, when each breath starts (s from the sequence's start), one more than the
    /// breaths: the last is the sequence's length. Regular breaths: `c · period`.
    starts: [Vec<f64>; 2],
    placements: [Placement; 2],
    rest: Rotation3<f64>,
    /// Clock time at which each sequence's frame 0 is taken.
    pub sequence_start_s: [f64; 2],
}

impl Motion {
    pub fn new(
        meta: &DatasetMeta,
        config: &MotionConfig,
        fidelity: Fidelity,
        cycles: u32,
        seed: u64,
    ) -> Self {
        let mut rng = SplitMix64::derive(seed, 1);
        let k = Vector3::from(config.breath_axis).normalize();
        // Irregular breaths draw from a stream of their own (a regular simulation's numbers
        // stay what they were).
        let mut spread = SplitMix64::derive(seed, 7);
        let mut uniform = |half: f64| 1.0 + half * (2.0 * spread.uniform() - 1.0);
        let breaths = (0..cycles.max(1))
            .map(|_| {
                let amp = if config.amplitude_spread > 0.0 {
                    config.breath_amplitude_rad * uniform(config.amplitude_spread)
                } else {
                    config.breath_amplitude_rad * (1.0 + config.amplitude_variation * rng.normal())
                };
                // Tilt the axis by a random small rotation.
                let tilt = Vector3::new(rng.normal(), rng.normal(), rng.normal())
                    * (config.axis_variation_rad / 3f64.sqrt());
                Breath {
                    amplitude: amp,
                    axis: Rotation3::new(tilt) * k,
                }
            })
            .collect();
        let placements = [
            placement(meta, 1, 170.0, 100.0, 3f64.to_radians(), &mut rng),
            placement(meta, 2, 175.0, 92.0, -2f64.to_radians(), &mut rng),
        ];
        let period = meta.frames_per_cycle as f64 / meta.fps;
        let starts: [Vec<f64>; 2] = std::array::from_fn(|_| {
            let mut at = 0.0;
            let mut s = vec![0.0];
            for c in 0..cycles.max(1) {
                at = if config.period_spread > 0.0 {
                    at + period * uniform(config.period_spread)
                } else {
                    (c + 1) as f64 * period
                };
                s.push(at);
            }
            s
        });
        let c1_length = starts[0].last().copied().unwrap_or(period);
        Motion {
            config: config.clone(),
            fidelity,
            meta: meta.clone(),
            breaths,
            starts,
            placements,
            rest: Rotation3::new(Vector3::from(config.rest_rotation)),
            // The robot scans C1 for all cycles, then C2, one second later.
            sequence_start_s: [0.5, 0.5 + c1_length + 1.0],
        }
    }

    pub fn period_s(&self) -> f64 {
        self.meta.frames_per_cycle as f64 / self.meta.fps
    }

    /// Breast rotation `R` of `T_M'^M` at cycle `c` and phase fraction `φ`.
    pub fn breast_rotation(&self, cycle: u32, phi: f64) -> Rotation3<f64> {
        let b = self.breaths[(cycle as usize).min(self.breaths.len() - 1)];
        let w = (std::f64::consts::PI * phi).sin().powi(4);
        Rotation3::new(b.axis * (b.amplitude * w)) * self.rest
    }

    /// How many frames a sequence has: its breaths' length at `fps`.
    pub fn frames(&self, sequence: u8) -> u32 {
        if !self.config.is_irregular() {
            return self.meta.frames_per_cycle * self.breaths.len() as u32;
        }
        let s = &self.starts[sequence as usize - 1];
        (s.last().copied().unwrap_or(0.0) * self.meta.fps).round() as u32
    }

    /// (cycle, phase fraction) of a sequence at clock time `t`.
    pub fn breath_state(&self, sequence: u8, t: f64) -> (u32, f64) {
        let since = t - self.sequence_start_s[sequence as usize - 1];
        if self.config.period_spread > 0.0 {
            let s = &self.starts[sequence as usize - 1];
            let last = self.breaths.len() - 1;
            let c = s[1..].partition_point(|&end| end <= since).min(last);
            let phi = ((since - s[c]) / (s[c + 1] - s[c])).max(0.0);
            return (c as u32, phi);
        }
        let x = (since / self.period_s()).max(0.0);
        let c = x.floor();
        ((c as u32).min(self.breaths.len() as u32 - 1), x - c)
    }

    /// The breast's true rotation `R` of `T_M'^M` in a sequence at clock time `t`.
    pub fn rotation_at(&self, sequence: u8, t: f64) -> Rotation3<f64> {
        let (cycle, phi) = self.breath_state(sequence, t);
        self.breast_rotation(cycle, phi)
    }

    /// Probe-to-breast pose at clock time `t` (in-plane wobble, and in `realistic`
    /// mode the out-of-plane drift).
    pub fn probe_in_breast(&self, sequence: u8, t: f64) -> Pose {
        let p = &self.placements[sequence as usize - 1];
        let c = &self.config;
        let w = |i: usize| p.wander[i].at(t);
        // In-plane: translation along probe x and y, rotation about probe z.
        let mut local_t = Vector3::new(c.wobble_mm * w(0), c.wobble_mm * 0.5 * w(1), 0.0);
        let mut local_r = Vector3::new(0.0, 0.0, c.wobble_rad * w(2));
        if c.sweep_mm != 0.0 {
            // The two curves' sweeps a quarter period apart.
            let phase = std::f64::consts::FRAC_PI_2 * (sequence as f64 - 1.0);
            local_t.x += c.sweep_mm * (std::f64::consts::TAU * c.sweep_hz * t + phase).sin();
        }
        if c.slide_mm != 0.0 || c.slide_rad != 0.0 {
            // About the waveform's mean (3/8), so that the probe rests where it was put.
            let (_, phi) = self.breath_state(sequence, t);
            let b = (std::f64::consts::PI * phi).sin().powi(4) - 0.375;
            local_t.x += c.slide_mm * b;
            local_r.z += c.slide_rad * b;
        }
        if self.fidelity == Fidelity::Realistic {
            local_t.z = c.drift_mm * w(3);
            local_r.x = c.drift_rad * w(4);
            local_r.y = c.drift_rad * w(5);
        }
        let nominal = Pose {
            rotation: UnitQuaternion::from_rotation_matrix(&p.axes),
            translation: p.origin,
        };
        let wobble = Pose {
            rotation: UnitQuaternion::from_scaled_axis(local_r),
            translation: local_t,
        };
        // The wobble acts in the probe's own frame, about the image's centre column top.
        let moved = nominal.compose(&wobble);
        match &p.body {
            Some(body) => moved.compose(body),
            None => moved,
        }
    }

    /// The true probe-to-tracker pose `T_S^R` at clock time `t`.
    pub fn probe_in_tracker(&self, sequence: u8, t: f64) -> Pose {
        let r = self.rotation_at(sequence, t);
        let t0 = Vector3::from(self.meta.bracket_to_breast_translation_mm);
        // M'→M is x ↦ R x + t0, so M→M' is x ↦ Rᵀ (x − t0); M'→R adds the bracket origin.
        let m_to_bracket = Pose {
            rotation: UnitQuaternion::from_rotation_matrix(&r.inverse()),
            translation: -(r.inverse() * t0),
        };
        let bracket_to_tracker = self.meta.bracket.bracket_to_tracker();
        bracket_to_tracker
            .compose(&m_to_bracket)
            .compose(&self.probe_in_breast(sequence, t))
    }
}

/// Probe axes such that the image plane is the curve's plane, marker 1 lands at pixel
/// `(u1, v1)`, the curve runs towards +u tilted by `tilt`, and depth (+v) points into
/// the breast (towards the Z axis).
fn placement(
    meta: &DatasetMeta,
    sequence: u8,
    u1: f64,
    v1: f64,
    tilt: f64,
    rng: &mut SplitMix64,
) -> Placement {
    let m = meta.markers(sequence);
    let first = Vector3::from(m[0]);
    let last = Vector3::from(m[m.len() - 1]);
    // −e_x points from marker 1 to marker 4 (x_s = −k_u(u + c_u)).
    let d = (first - last).normalize();
    // The plane normal is the curve plane's: ŷ for C1 (y = 0), x̂ for C2 (x = 0).
    let plane_normal = if sequence == 1 {
        -Vector3::y()
    } else {
        Vector3::x()
    };
    let n = plane_normal.cross(&d).normalize(); // in-plane, ⟂ d, with e_x × e_y = plane_normal
    let (s, c) = tilt.sin_cos();
    let ex = d * c + n * s;
    let ey = -d * s + n * c;
    let ez = ex.cross(&ey);
    let axes = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[ex, ey, ez]));
    let g = &meta.image;
    let [ku, kv] = g.mm_per_px;
    let (origin, body) = match g.map {
        ImageMap::Paper {
            origin_px,
            probe_thickness_mm,
        } => {
            let xs = -ku * (u1 + origin_px[0]);
            let ys = kv * (v1 - origin_px[1]);
            (
                first - ex * xs - ey * ys + ez * (probe_thickness_mm / 2.0),
                None,
            )
        }
        ImageMap::Matrix(m) => {
            // The image frame F: pixel (u, v) at (−k_u u, k_v v, 0), its normal −k_z w.
            // The body's frame from F's is `M · D⁻¹`, D = diag(−k_u, k_v, −k_z): a rotation
            // (M is a rotation times its column lengths, right-handed).
            let kz = Vector3::new(m[(0, 2)], m[(1, 2)], m[(2, 2)]).norm();
            let d_inv = Matrix4::from_diagonal(&nalgebra::Vector4::new(
                -1.0 / ku,
                1.0 / kv,
                -1.0 / kz,
                1.0,
            ));
            let f_to_body = Pose::from_matrix(&(m * d_inv));
            (
                first - ex * (-ku * u1) - ey * (kv * v1),
                Some(f_to_body.inverse()),
            )
        }
    };
    let wander = std::array::from_fn(|_| Wander::new(rng, 0.11));
    Placement {
        axes,
        origin,
        wander,
        body,
    }
}

/// Tracker noise: a small random rigid motion applied to the true pose.
pub fn tracker_noise(rng: &mut SplitMix64, config: &MotionConfig) -> Pose {
    let st = config.tracker_noise_mm / 3f64.sqrt();
    let sr = config.tracker_rot_noise_rad / 3f64.sqrt();
    Pose {
        rotation: UnitQuaternion::from_scaled_axis(
            Vector3::new(rng.normal(), rng.normal(), rng.normal()) * sr,
        ),
        translation: Vector3::new(rng.normal(), rng.normal(), rng.normal()) * st,
    }
}
