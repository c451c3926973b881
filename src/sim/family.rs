//! Named simulated rigs (`sonocal simulate --scenario`) and random members of the
//! family (`--scenario random`): the echo models, ball sizes, probe motions and lags a
//! real rig can have, each drawn from its seed.

use super::echo::{EchoModel, PulseEcho};
use super::phantom::Fidelity;
use super::SimConfig;
use crate::rng::SplitMix64;

/// A preset rig. Each starts from the default phantom and changes what its name says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scenario {
    /// Today's phantom, unchanged.
    Default,
    /// Pulse-echo balls clipped into a plateau ~6 px tall, comet tail, speckle on the echo.
    Saturated,
    /// `saturated` at 800×600 and 0.09 mm/px.
    Fine,
    /// A 4 MHz probe, no comet tail, tissue above the balls, unclipped.
    Physical,
    /// A 12 MHz probe, narrow unclipped echoes.
    HighFrequency,
    /// `saturated` with the frames stamped 40 ms late and the robot sweeping the probe.
    Lag,
    /// The robot holds the probe still on the breast (no wobble, no sweep): a lag cannot
    /// be seen.
    Still,
    /// 1.5 mm balls, and dataset.json saying 1.0 mm.
    BigBall,
    /// A lab's rig ([`real_rig`]): the probe's tracked body mounted at an angle (a probe
    /// calibration's ImageToProbe), the bracket located by a reference body with axes of its
    /// own (`tracker_to_bracket`, poses `ProbeToReference`), irregular breaths phased from
    /// the markers' motion, and frames stamped 65 ms late with that lag given.
    RealRig,
    /// A random member of the family, drawn from the seed ([`random_member`]).
    Random,
    /// A random member whose probe rests on the breast, with a lag the lab has not
    /// measured ([`resting_member`]).
    Resting,
}

impl Scenario {
    pub const ALL: [Scenario; 11] = [
        Scenario::Default,
        Scenario::Saturated,
        Scenario::Fine,
        Scenario::Physical,
        Scenario::HighFrequency,
        Scenario::Lag,
        Scenario::Still,
        Scenario::BigBall,
        Scenario::RealRig,
        Scenario::Random,
        Scenario::Resting,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Scenario::Default => "default",
            Scenario::Saturated => "saturated",
            Scenario::Fine => "fine",
            Scenario::Physical => "physical",
            Scenario::HighFrequency => "high-frequency",
            Scenario::Lag => "lag",
            Scenario::Still => "still",
            Scenario::BigBall => "big-ball",
            Scenario::RealRig => "real-rig",
            Scenario::Random => "random",
            Scenario::Resting => "resting",
        }
    }

    pub fn parse(s: &str) -> Option<Scenario> {
        Scenario::ALL.into_iter().find(|x| x.name() == s)
    }

    /// The rig: `fidelity`, `cycles` and `seed` as given.
    pub fn config(self, fidelity: Fidelity, cycles: u32, seed: u64) -> SimConfig {
        let mut c = SimConfig::new(fidelity, cycles, seed);
        match self {
            Scenario::Default => {}
            Scenario::Saturated => c.ultrasound.echo = EchoModel::Pulse(saturated()),
            Scenario::Fine => {
                c.ultrasound.echo = EchoModel::Pulse(saturated());
                c.meta.image.width = 800;
                c.meta.image.height = 600;
                c.meta.image.mm_per_px = [0.09, 0.09];
            }
            Scenario::Physical => {
                c.ultrasound.echo = EchoModel::Pulse(PulseEcho {
                    frequency_mhz: 4.0,
                    gain_db: 24.0,
                    tail_db: None,
                    background: 0.7,
                    speckle: 0.2,
                    ..PulseEcho::default()
                })
            }
            Scenario::HighFrequency => {
                c.ultrasound.echo = EchoModel::Pulse(PulseEcho {
                    frequency_mhz: 12.0,
                    gain_db: 22.0,
                    ..PulseEcho::default()
                })
            }
            Scenario::Lag => {
                c.ultrasound.echo = EchoModel::Pulse(saturated());
                c.lag_s = 0.040;
                c.motion.sweep_mm = 4.0;
            }
            Scenario::Still => {
                c.motion.wobble_mm = 0.0;
                c.motion.wobble_rad = 0.0;
                c.motion.drift_mm = 0.0;
                c.motion.drift_rad = 0.0;
                c.lag_s = 0.040;
            }
            Scenario::BigBall => {
                c.ultrasound.echo = EchoModel::Pulse(PulseEcho::default());
                c = c.with_ball_radius(1.5, 1.0);
            }
            Scenario::RealRig => real_rig(&mut c),
            Scenario::Random => random_member(&mut c),
            Scenario::Resting => resting_member(&mut c),
        }
        c
    }
}

/// The lag a real rig's frames are stamped with, s, and its dataset.json gives (PLUS's own
/// water-tank recording measured −65 ms the other way round).
pub const REAL_RIG_LAG_S: f64 = 0.065;

/// A lab's rig in `c`: the image → probe map a full ImageToProbe matrix (the marker body
/// turned by Euler angles (0.35, −0.6, 1.9) rad against the image, 0.1148 × 0.1102 mm
/// pixels, a 0.112 mm out-of-plane column, offset (21, −63.5, 14) mm), the bracket a rigid
/// `tracker_to_bracket` whose frame is turned (0.2, −0.15, 2.4) rad and offset
/// (−410, 260, 1890) mm, the tracked poses `ProbeToReference`, irregular breaths
/// ([`super::MotionConfig::irregular`]) phased by `motion`, and the frames stamped
/// [`REAL_RIG_LAG_S`] late, the lag given in dataset.json.
pub fn real_rig(c: &mut SimConfig) {
    use nalgebra::{Matrix4, Rotation3, UnitQuaternion, Vector3};
    let r = Rotation3::from_euler_angles(0.35, -0.6, 1.9);
    let scale = [0.1148, 0.1102, 0.112];
    let mut m = Matrix4::identity();
    for col in 0..3 {
        for row in 0..3 {
            m[(row, col)] = r[(row, col)] * scale[col];
        }
    }
    m[(0, 3)] = 21.0;
    m[(1, 3)] = -63.5;
    m[(2, 3)] = 14.0;
    let (w, h) = (c.meta.image.width, c.meta.image.height);
    if let Ok(g) = crate::geometry::ImageGeometry::from_matrix(w, h, m) {
        c.meta.image = g;
    }
    let bracket = crate::geometry::Pose {
        rotation: UnitQuaternion::from_euler_angles(0.2, -0.15, 2.4),
        translation: Vector3::new(-410.0, 260.0, 1890.0),
    };
    c.meta.bracket = crate::geometry::Bracket::Matrix(bracket.matrix());
    c.meta.probe_transform = "ProbeToReference".into();
    c.meta.tracker_lag_s = REAL_RIG_LAG_S;
    c.lag_s = REAL_RIG_LAG_S;
    c.meta.breathing = crate::recording::PhaseRule::Motion;
    c.motion = c.motion.clone().irregular();
}

/// A 5 MHz echo clipped over ~6 px (49 dB over the tissue), a moderate comet tail,
/// some speckle on the echo.
fn saturated() -> PulseEcho {
    PulseEcho {
        gain_db: 49.0,
        tail_db: Some(-12.0),
        speckle: 0.15,
        ..PulseEcho::default()
    }
}

/// Draws a member of the family into `c` from `c.seed`: a pulse-echo probe of 3–12 MHz;
/// the ball's echo 25–60 dB over the tissue (unclipped to clipped over ~8 px); speckle
/// on the echo 0–0.3 (a steel ball is a specular reflector: its own echo fluctuates
/// little); no comet tail (1 in 4) or a first reverberation −20 to −3 dB; gel to tissue
/// above the balls; ±2 dB/cm of depth gain; 45–60 dB of compression;
/// balls of 0.75–1.5 mm radius (1 in 4 with dataset.json left at 1.0 mm); pixels of
/// 0.09, 0.1148 or 0.14 mm; frames stamped −80 to +80 ms off the tracker (1 in 2, realistic
/// rigs only: an ideal one's tracker is synchronised with the frames); the
/// robot sweeping the probe 2–5 mm at 0.2–0.6 Hz (1 in 2) or only its wobble.
pub fn random_member(c: &mut SimConfig) {
    let mut r = SplitMix64::derive(c.seed, 0xFA_3117);
    let mut u = |lo: f64, hi: f64| lo + (hi - lo) * r.uniform();
    let frequency_mhz = u(3.0, 12.0);
    let gain_db = u(25.0, 60.0);
    let speckle = u(0.0, 0.3);
    let tail = u(0.0, 1.0) >= 0.25;
    let tail_db = u(-20.0, -3.0);
    let tail_decay_db = u(0.5, 3.0);
    let background = (u(0.03f64.ln(), 0.9f64.ln())).exp();
    let tgc_db_per_cm = u(-2.0, 2.0);
    let dynamic_range_db = u(45.0, 60.0);
    c.ultrasound.echo = EchoModel::Pulse(PulseEcho {
        frequency_mhz,
        gain_db,
        speckle,
        tail_db: tail.then_some(tail_db),
        tail_decay_db,
        background,
        tgc_db_per_cm,
        dynamic_range_db,
        ..PulseEcho::default()
    });
    let radius = u(0.75, 1.5);
    let nominal = if u(0.0, 1.0) < 0.25 { 1.0 } else { radius };
    *c = c.clone().with_ball_radius(radius, nominal);
    let pixel = u(0.0, 3.0);
    if pixel < 1.0 {
        c.meta.image.width = 800;
        c.meta.image.height = 600;
        c.meta.image.mm_per_px = [0.09, 0.09];
    } else if pixel >= 2.0 {
        c.meta.image.mm_per_px = [0.14, 0.14];
    }
    let lagged = u(0.0, 1.0) < 0.5;
    let lag = u(-0.080, 0.080);
    // An ideal rig's tracker is synchronised with the frame grabber: no lag.
    c.lag_s = if lagged && c.fidelity == Fidelity::Realistic {
        lag
    } else {
        0.0
    };
    let sweep = u(0.0, 1.0) < 0.5;
    let (amp, hz) = (u(2.0, 5.0), u(0.2, 0.6));
    if sweep {
        c.motion.sweep_mm = amp;
        c.motion.sweep_hz = hz;
    }
}

/// A random member ([`random_member`]'s echo, balls and pixels) whose probe rests on the
/// breast: no sweep; the robot's wobble 0–0.4 mm and 0–0.4°; the skin sliding under the
/// probe with the breath by 0–1.6 mm and 0–1.2° at its peak (1 in 4 with none: a probe
/// quite still against the breast); the frames stamped 20–150 ms late (realistic rigs),
/// a lag dataset.json does not give.
pub fn resting_member(c: &mut SimConfig) {
    random_member(c);
    let mut r = SplitMix64::derive(c.seed, 0x5E_571);
    let mut u = |lo: f64, hi: f64| lo + (hi - lo) * r.uniform();
    c.motion.sweep_mm = 0.0;
    c.motion.wobble_mm = u(0.0, 0.4);
    c.motion.wobble_rad = u(0.0, 0.4f64.to_radians());
    let sliding = u(0.0, 1.0) >= 0.25;
    let (mm, rad) = (u(0.0, 1.6), u(0.0, 1.2f64.to_radians()));
    if sliding {
        c.motion.slide_mm = mm;
        c.motion.slide_rad = rad;
    }
    let lag = u(0.020, 0.150);
    c.lag_s = if c.fidelity == Fidelity::Realistic {
        lag
    } else {
        0.0
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_members_are_valid() {
        for s in Scenario::ALL {
            assert_eq!(Scenario::parse(s.name()), Some(s));
            s.config(Fidelity::Realistic, 1, 3)
                .validate()
                .expect("valid");
        }
        for seed in 0..200 {
            for s in [Scenario::Random, Scenario::Resting] {
                let c = s.config(Fidelity::Realistic, 1, seed);
                c.validate().expect("valid member");
                assert_eq!(c, s.config(Fidelity::Realistic, 1, seed));
            }
        }
    }
}
