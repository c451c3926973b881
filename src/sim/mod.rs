//! The simulated 4-D phantom (`sonocal simulate`): two sequences × N cycles × 90
//! frames of B-mode images with tracked probe poses and the ground truth. Uses the
//! recording (what it produces), geometry, rng and par only; [`phantom`] moves it,
//! [`ultrasound`] draws the frame and the classic ball, [`echo`] and [`pulse`] the
//! pulse-echo ball, [`family`] the scenarios.

pub mod echo;
pub mod family;
pub mod phantom;
pub mod pulse;
pub mod tank;
pub mod tissue;
pub mod ultrasound;

use std::sync::Arc;

use nalgebra::Vector3;

pub use echo::{EchoModel, PulseEcho};
pub use family::Scenario;
pub use phantom::{Fidelity, MotionConfig};
pub use ultrasound::UltrasoundConfig;

use crate::geometry::rotation_vector;
use crate::image::GrayImage;
use crate::recording::{
    Dataset, DatasetMeta, EchoTruth, FrameEntry, FrameSource, PoseSample, Truth, TruthPhase,
};
use crate::rng::SplitMix64;
use phantom::{tracker_noise, Motion};
use ultrasound::{BallInImage, Scene};

#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    pub fidelity: Fidelity,
    pub cycles: u32,
    pub seed: u64,
    pub meta: DatasetMeta,
    pub motion: MotionConfig,
    pub ultrasound: UltrasoundConfig,
    /// How late the frames' timestamps are against the tracker's clock, s: a frame taken
    /// at tracker time `t` is stamped `t + lag_s`.
    pub lag_s: f64,
}

impl SimConfig {
    pub fn new(fidelity: Fidelity, cycles: u32, seed: u64) -> Self {
        SimConfig {
            fidelity,
            cycles: cycles.max(1),
            seed,
            meta: DatasetMeta::paper_default(),
            motion: MotionConfig::default(),
            ultrasound: UltrasoundConfig::default(),
            lag_s: 0.0,
        }
    }

    /// Balls of radius `true_mm`, and `dataset.json` saying `nominal_mm`.
    pub fn with_ball_radius(mut self, true_mm: f64, nominal_mm: f64) -> Self {
        self.ultrasound.ball_radius_mm = true_mm;
        self.meta.ball_radius_mm = nominal_mm;
        self
    }

    /// Checks what a user can set; the error names the setting.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.lag_s.is_finite() && self.lag_s.abs() <= 1.0) {
            return Err(format!("lag {} s: must be within ±1 s", self.lag_s));
        }
        let r = self.ultrasound.ball_radius_mm;
        if !(r.is_finite() && r > 0.0 && r <= crate::recording::MAX_BALL_RADIUS_MM) {
            return Err(format!(
                "ball radius {r} mm: must be above 0 and at most 10 mm"
            ));
        }
        let m = &self.motion;
        for (name, v) in [("sweep", m.sweep_mm), ("sweep frequency", m.sweep_hz)] {
            if !(v.is_finite() && (0.0..=50.0).contains(&v)) {
                return Err(format!("{name} {v}: must be in [0, 50]"));
            }
        }
        if let EchoModel::Pulse(p) = &self.ultrasound.echo {
            p.validate()?;
        }
        Ok(())
    }

    /// What `truth.json` records of the echo: where it really is against the centre.
    pub fn echo_truth(&self) -> EchoTruth {
        let us = &self.ultrasound;
        let r = us.ball_radius_mm;
        let echo_to_centre_mm = match &us.echo {
            // The classic cap echo's peak is on the sphere's surface, one radius up.
            EchoModel::Classic => r,
            EchoModel::Pulse(p) => {
                pulse::cap_profile(p, r, beam_thickness_mm(&self.meta.image) / 4.0).0
            }
        };
        EchoTruth {
            ball_radius_mm: r,
            echo_to_centre_mm,
            offset_mm: echo_to_centre_mm - self.meta.ball_radius_mm,
            model: serde_json::to_value(&us.echo).unwrap_or_default(),
        }
    }
}

/// Frame times, tracker samples and truth of one acquisition, without pixels.
#[derive(Debug, Clone)]
pub struct Plan {
    pub motion: Motion,
    pub frames: Vec<PlannedFrame>,
    pub poses: [Vec<PoseSample>; 2],
    pub truth: Truth,
}

/// One frame of a [`Plan`]: (sequence, frame, timestamp, scene).
pub type PlannedFrame = (u8, u32, f64, Scene);

/// Lays out the acquisition: where every ball is in every frame, what the tracker reports.
pub fn plan(config: &SimConfig) -> Plan {
    let meta = &config.meta;
    let motion = Motion::new(
        meta,
        &config.motion,
        config.fidelity,
        config.cycles,
        config.seed,
    );
    let realistic = config.fidelity == Fidelity::Realistic;
    let fpc = meta.frames_per_cycle;
    let mut jitter_rng = SplitMix64::derive(config.seed, 2);
    let mut frames = Vec::new();
    let mut markers_px = std::collections::BTreeMap::new();
    // Frames: taken at tracker time `t`, stamped `t + lag` (whole nanoseconds).
    let lag = config.lag_s;
    let mut taken: Vec<f64> = Vec::new();
    // Irregular breaths: every frame's true rotation (a phase is then judged by its frames').
    let irregular = config.motion.is_irregular();
    let mut frame_rotations = std::collections::BTreeMap::new();
    for seq in 1..=2u8 {
        let mut per_frame = Vec::new();
        let mut rotations = Vec::new();
        for f in 0..motion.frames(seq) {
            let nominal = motion.sequence_start_s[seq as usize - 1] + f as f64 / meta.fps;
            let t = if realistic {
                nominal + config.motion.frame_jitter_s * jitter_rng.normal()
            } else {
                nominal
            };
            // The frame grabber stamps whole nanoseconds; the scene is at the instant
            // the stamp stands for, `lag` earlier on the tracker's clock.
            let stamp = crate::recording::whole_ns(t + lag);
            let at = stamp - lag;
            let scene = scene_at(&motion, seq, at, &config.ultrasound);
            per_frame.push(scene.balls.iter().map(|b| [b.u, b.v]).collect::<Vec<_>>());
            if irregular {
                let rv = rotation_vector(motion.rotation_at(seq, at).matrix());
                rotations.push([rv.x, rv.y, rv.z]);
            }
            frames.push((seq, f, stamp, scene));
            taken.push(at);
        }
        markers_px.insert(seq.to_string(), per_frame);
        if irregular {
            frame_rotations.insert(seq.to_string(), rotations);
        }
    }

    let mut noise_rng = SplitMix64::derive(config.seed, 3);
    let poses = std::array::from_fn(|i| {
        let seq = i as u8 + 1;
        let times: Vec<f64> = if realistic {
            // The tracker's own clock: 60 Hz from a random offset, spanning the frames
            // (and their stamps, `lag` away).
            let margin = 0.05 + lag.abs();
            let first = motion.sequence_start_s[i] - margin;
            let last = motion.sequence_start_s[i] + motion.frames(seq) as f64 / meta.fps + margin;
            let dt = 1.0 / config.motion.tracker_hz;
            let start = first + noise_rng.uniform() * dt;
            (0..)
                .map(|k| start + k as f64 * dt)
                .take_while(|&t| t <= last)
                .collect()
        } else {
            // Synchronised with the frame grabber: exact poses at the frames' instants
            // (their stamps when there is no lag).
            frames
                .iter()
                .zip(&taken)
                .filter(|(f, _)| f.0 == seq)
                .map(|(f, &at)| if lag == 0.0 { f.2 } else { at })
                .collect()
        };
        times
            .into_iter()
            .enumerate()
            .map(|(k, t)| {
                let t = crate::recording::whole_ns(t);
                let mut pose = motion.probe_in_tracker(seq, t);
                if realistic {
                    pose = pose.compose(&tracker_noise(&mut noise_rng, &config.motion));
                }
                // What a tracker would report; a reader of these numbers normalises them
                // again (a last-bit difference from `pose`, ~1e-12 relative).
                let q = pose.rotation.quaternion();
                PoseSample {
                    timestamp_s: t,
                    pose,
                    ndi_quaternion: [q.w, q.i, q.j, q.k],
                    line: k + 2,
                }
            })
            .collect()
    });

    let phases = (0..config.cycles)
        .flat_map(|c| (0..fpc).map(move |p| (c, p)))
        .map(|(cycle, phase)| {
            let r = motion.breast_rotation(cycle, phase as f64 / fpc as f64);
            let rv = rotation_vector(r.matrix());
            TruthPhase {
                cycle,
                phase,
                rotation_vector: [rv.x, rv.y, rv.z],
            }
        })
        .collect();
    Plan {
        motion,
        frames,
        poses,
        truth: Truth {
            phases,
            markers_px,
            frame_rotations,
            lag_s: (lag != 0.0).then_some(lag),
            echo: (config.ultrasound.echo != EchoModel::Classic
                || config.ultrasound.ball_radius_mm != meta.ball_radius_mm
                || meta.ball_radius_mm != crate::recording::DEFAULT_BALL_RADIUS_MM)
                .then(|| config.echo_truth()),
        },
    }
}

/// The beam's thickness a rig's echoes are drawn with: eq. 6's `p`, or for a probe
/// calibration's matrix (which states none) [`DEFAULT_BEAM_THICKNESS_MM`].
pub fn beam_thickness_mm(g: &crate::geometry::ImageGeometry) -> f64 {
    g.beam_thickness_mm().unwrap_or(DEFAULT_BEAM_THICKNESS_MM)
}

/// The paper's 9 mm beam, for rigs whose geometry does not state one.
pub const DEFAULT_BEAM_THICKNESS_MM: f64 = 9.0;

/// Where each ball of the sequence's curve is in the image at clock time `t`.
fn scene_at(motion: &Motion, sequence: u8, t: f64, us: &UltrasoundConfig) -> Scene {
    let meta = &motion.meta;
    let g = &meta.image;
    let probe_in_breast = motion.probe_in_breast(sequence, t);
    let breast_to_probe = probe_in_breast.inverse();
    let balls: Vec<BallInImage> = meta
        .markers(sequence)
        .iter()
        .map(|p| {
            let ps = breast_to_probe.transform_point(&Vector3::from(*p));
            let [u, v, out_of_plane_mm] = g.probe_to_image(&ps);
            BallInImage {
                u,
                v,
                out_of_plane_mm,
            }
        })
        .collect();
    // The balls sit on the skin: the skin line runs one radius below their centres.
    let n = balls.len() as f64;
    let (mu, mv) = (
        balls.iter().map(|b| b.u).sum::<f64>() / n,
        balls.iter().map(|b| b.v).sum::<f64>() / n,
    );
    let (mut suv, mut suu) = (0.0, 0.0);
    for b in &balls {
        suv += (b.u - mu) * (b.v - mv);
        suu += (b.u - mu) * (b.u - mu);
    }
    let slope = if suu > 0.0 { suv / suu } else { 0.0 };
    let drop = us.ball_radius_mm / g.mm_per_px[1] * (1.0 + slope * slope).sqrt();
    let skin = (mv - slope * mu + drop, slope);
    Scene {
        width: g.width as usize,
        height: g.height as usize,
        mm_per_px: g.mm_per_px,
        probe_thickness_mm: beam_thickness_mm(g),
        balls,
        skin,
        // The recording moves with the skin: centred on the markers, its top at the skin.
        tissue: us.tissue.as_deref().map(|b| {
            let since = t - motion.sequence_start_s[sequence as usize - 1];
            b.place(sequence, since, mu, skin.0 + skin.1 * mu)
        }),
    }
}

/// Renders every frame, on all cores, calling `progress` once per frame.
pub fn render_frames(
    config: &SimConfig,
    plan: &Plan,
    progress: &(dyn Fn() + Sync),
) -> Vec<GrayImage> {
    crate::par::map(&plan.frames, |frame| {
        let img = render_frame(config, frame);
        progress();
        img
    })
}

/// Renders one planned frame `(sequence, frame, timestamp, scene)`: the same pixels
/// whichever order or batch frames are rendered in (each frame's speckle has its own seed).
pub fn render_frame(config: &SimConfig, (seq, f, _, scene): &PlannedFrame) -> GrayImage {
    let mut rng = SplitMix64::derive(config.seed, 1000 + ((*seq as u64) << 32) + *f as u64);
    render(scene, &config.ultrasound, &mut rng)
}

/// Renders one frame; `rng` drives the speckle. The balls' echo is drawn by
/// `config.echo`: the classic drawing ([`ultrasound`]) or the pulse-echo model ([`pulse`]).
pub fn render(scene: &Scene, config: &UltrasoundConfig, rng: &mut SplitMix64) -> GrayImage {
    match &config.echo {
        EchoModel::Classic => ultrasound::render_classic(scene, config, rng),
        EchoModel::Pulse(p) => pulse::render_pulse(scene, config, p, rng),
    }
}

/// The rig's dataset.json: a lag its configuration states (a lab that measured it) or no
/// lag at all (a synchronised rig) is declared, `tracker_lag_s`; a lag the simulation
/// adds beyond a configuration that states none is the lab's unknown, left out.
pub fn declared(config: &SimConfig) -> DatasetMeta {
    let mut meta = config.meta.clone();
    if meta.tracker_lag_known == crate::recording::LagKnown::Unknown
        && (meta.tracker_lag_s != 0.0 || config.lag_s == 0.0)
    {
        meta.tracker_lag_known = crate::recording::LagKnown::Given;
    }
    meta
}

/// Simulates an acquisition into an in-memory [`Dataset`].
pub fn simulate(config: &SimConfig, progress: &(dyn Fn() + Sync)) -> Dataset {
    let plan = plan(config);
    let images = render_frames(config, &plan, progress);
    let frames = plan
        .frames
        .iter()
        .zip(images)
        .map(|((seq, f, t, _), img)| FrameEntry {
            sequence: *seq,
            frame: *f,
            timestamp_s: *t,
            source: FrameSource::Memory(Arc::new(img)),
            line: 0,
        })
        .collect();
    Dataset {
        root: None,
        meta: declared(config),
        frames,
        poses: plan.poses,
        truth: Some(plan.truth),
        warnings: Vec::new(),
        frames_left_out: 0,
    }
}
