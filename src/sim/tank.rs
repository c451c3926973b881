//! A simulated water-tank recording for temporal calibration (`sonocal simulate
//! --scenario water-tank`, docs/simulator.md): a probe moved up and down by hand over a
//! tank's flat bottom, tilting and drifting a little, its frames stamped `lag_s` late
//! against a tracker that samples it on its own clock.
//!
//! Drawn independently of [`crate::temporal`]'s picture of a line: each pixel's echo is
//! the bottom's specular reflection (Gaussian rise, a tail into the bottom, its strength
//! varying along the bottom), its reverberation at twice the depth, the probe's ringdown
//! near the face, a fixed line-like artefact that does not move with the probe, and
//! Rayleigh speckle in every frame.

use nalgebra::{Matrix4, Rotation3, Vector3};

use crate::image::GrayImage;
use crate::rng::SplitMix64;

/// The recording's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct TankConfig {
    pub seed: u64,
    /// How late the frames' timestamps are against the tracker's, s.
    pub lag_s: f64,
    pub seconds: f64,
    pub frame_hz: f64,
    pub tracker_hz: f64,
    pub width: usize,
    pub height: usize,
    pub mm_per_px: f64,
    /// The reverberation's strength against the bottom's echo (a multiple at twice the
    /// depth; 0.3 by default, 1 at most: as bright as the bottom).
    pub reverberation: f64,
}

impl Default for TankConfig {
    fn default() -> Self {
        TankConfig {
            seed: 1,
            lag_s: 0.0,
            seconds: 12.0,
            frame_hz: 30.0,
            tracker_hz: 60.0,
            width: 320,
            height: 320,
            mm_per_px: 0.125,
            reverberation: 0.3,
        }
    }
}

/// A simulated recording: frames with their (late) timestamps, the tracker's samples on
/// its own clock.
#[derive(Debug, Clone)]
pub struct TankRecording {
    pub config: TankConfig,
    pub frames: Vec<(f64, GrayImage)>,
    /// `(timestamp, ProbeToTracker, ReferenceToTracker)` per tracker sample.
    pub tracker: Vec<(f64, Matrix4<f64>, Matrix4<f64>)>,
}

/// The hand's motion at time `t`: the probe's height above the bottom (mm, along the
/// bottom's normal), its tilt in the image plane (rad) and its drift along the image's
/// width (mm). Periods of 0.8–1.4 s, depths of 8–32 mm, a slow swell.
pub fn hand(t: f64) -> (f64, f64, f64) {
    use std::f64::consts::TAU;
    // The phase of a frequency 0.95 ± 0.25 Hz varying over 6.1 s.
    let phase = TAU * (0.95 * t - 0.25 * 6.1 / TAU * ((TAU * t / 6.1).cos() - 1.0));
    let h =
        20.0 + 7.0 * phase.sin() + 1.5 * (2.0 * phase + 0.7).sin() + 1.0 * (TAU * 0.07 * t).sin();
    let tilt = (3.0 + 1.5 * (TAU * 0.21 * t + 1.0).sin()).to_radians();
    let drift = 2.0 * (TAU * 0.05 * t).sin();
    (h, tilt, drift)
}

/// The probe's orientation in the tracker's frame at rest, and the tank's.
fn probe_rest() -> Rotation3<f64> {
    Rotation3::from_scaled_axis(Vector3::new(0.4, -0.9, 0.3))
}

fn reference_to_tracker() -> Matrix4<f64> {
    let r = Rotation3::from_scaled_axis(Vector3::new(-0.2, 0.1, 1.3));
    let mut m = r.to_homogeneous();
    m[(0, 3)] = 120.0;
    m[(1, 3)] = -40.0;
    m[(2, 3)] = -900.0;
    m
}

/// `ProbeToTracker` at time `t`: the probe's image y (the beam) points down the tank's
/// normal, x along the image's width; tilted about its z, raised and drifted by [`hand`].
fn probe_to_tracker(t: f64) -> Matrix4<f64> {
    let (h, tilt, drift) = hand(t);
    let rest = probe_rest();
    let r = rest * Rotation3::from_axis_angle(&Vector3::z_axis(), tilt);
    let up = -(rest * Vector3::y());
    let bottom = Vector3::new(40.0, 25.0, -1100.0);
    let p = bottom + h * up + drift * (rest * Vector3::x());
    let mut m = r.to_homogeneous();
    m[(0, 3)] = p.x;
    m[(1, 3)] = p.y;
    m[(2, 3)] = p.z;
    m
}

fn rayleigh(rng: &mut SplitMix64, mean: f64) -> f64 {
    // Rayleigh with scale σ has mean σ·√(π/2).
    let sigma = mean / (std::f64::consts::PI / 2.0).sqrt();
    sigma * (-2.0 * (1.0 - rng.uniform()).ln()).sqrt()
}

/// One frame at true time `t`.
fn render(cfg: &TankConfig, t: f64, strength: &[f64], frame: u64) -> GrayImage {
    let (h, tilt, drift) = hand(t);
    let mut rng = SplitMix64::derive(cfg.seed, 0x7A4C_0000 + frame);
    let mut img = GrayImage::new(cfg.width, cfg.height);
    let (sigma, tail) = (0.25, 0.6);
    let echo = |d: f64, at: f64| {
        let z = d - at;
        if z < 0.0 {
            (-0.5 * (z / sigma).powi(2)).exp()
        } else {
            (-0.5 * (z / sigma).powi(2))
                .exp()
                .max(0.5 * (-z / tail).exp())
        }
    };
    for c in 0..cfg.width {
        let u = (c as f64 + 0.5 - 0.5 * cfg.width as f64) * cfg.mm_per_px;
        // Along the beam at lateral u the bottom is h / cos(tilt) + u·tan(tilt) away.
        let at = h / tilt.cos() + u * tilt.tan();
        // The bottom's reflectivity at this point of the bottom (fixed to the tank).
        let k = ((u + drift) / 0.5 + 200.0).clamp(0.0, (strength.len() - 2) as f64);
        let (i, f) = (k.floor() as usize, k.fract());
        let a = 170.0 * (strength[i] * (1.0 - f) + strength[i + 1] * f);
        for r in 0..cfg.height {
            let d = (r as f64 + 0.5) * cfg.mm_per_px;
            let mut v = a * echo(d, at) + cfg.reverberation * a * echo(d, 2.0 * at);
            v += 150.0 * (-d / 0.8).exp();
            v += 55.0 * (-0.5 * ((d - 33.0) / 0.2).powi(2)).exp();
            v = (v + rayleigh(&mut rng, 14.0)) * (0.8 + 0.4 * rng.uniform());
            img.data[r * cfg.width + c] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
    img
}

/// Simulates the recording: frames at `frame_hz` (each stamped its true time plus
/// `lag_s`, with 0.5 ms of timestamp noise), the tracker at `tracker_hz` on its own
/// clock (0.05 mm of position noise per axis).
pub fn simulate_tank(cfg: &TankConfig) -> TankRecording {
    let mut rng = SplitMix64::derive(cfg.seed, 0x7A4C);
    let strength: Vec<f64> = (0..1000).map(|_| 0.7 + 0.6 * rng.uniform()).collect();
    let n = (cfg.seconds * cfg.frame_hz).round() as usize;
    // The tracker starts before the first frame and ends after the last, beyond any lag.
    let start = 1.0;
    let true_times: Vec<f64> = (0..n)
        .map(|i| start + i as f64 / cfg.frame_hz + 0.001 * (rng.uniform() - 0.5))
        .collect();
    let stamps: Vec<f64> = true_times
        .iter()
        .map(|t| t + cfg.lag_s + 0.0005 * rng.normal())
        .collect();
    let idx: Vec<usize> = (0..n).collect();
    let images = crate::par::map(&idx, |&i| render(cfg, true_times[i], &strength, i as u64));
    let frames = stamps.into_iter().zip(images).collect();
    let m = ((cfg.seconds + 2.0 * start) * cfg.tracker_hz).round() as usize;
    let reference = reference_to_tracker();
    let tracker = (0..m)
        .map(|k| {
            let t = k as f64 / cfg.tracker_hz;
            let mut p = probe_to_tracker(t);
            for a in 0..3 {
                p[(a, 3)] += 0.05 * rng.normal();
            }
            (t, p, reference)
        })
        .collect();
    TankRecording {
        config: cfg.clone(),
        frames,
        tracker,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bottom is where the hand put it: in a frame's middle column the brightest row
    /// below the ringdown is the bottom's depth (h / cos tilt) within a pixel.
    #[test]
    fn the_bottom_is_drawn_at_the_hands_depth() {
        let cfg = TankConfig::default();
        let strength = vec![1.0; 1000];
        let t = 3.3;
        let img = render(&cfg, t, &strength, 0);
        let c = cfg.width / 2;
        let (h, tilt, _) = hand(t);
        let at = h / tilt.cos();
        // Mean of a 5-column band: the speckle averaged.
        let row = (40..cfg.height)
            .max_by_key(|&r| {
                (c - 2..=c + 2)
                    .map(|x| img.data[r * cfg.width + x] as u32)
                    .sum::<u32>()
            })
            .unwrap();
        let depth = (row as f64 + 0.5) * cfg.mm_per_px;
        assert!((depth - at).abs() < 2.0 * cfg.mm_per_px, "{depth} vs {at}");
    }
}
