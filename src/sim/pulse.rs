//! The balls' coherent pulse-echo drawing ([`super::echo::EchoModel::Pulse`]).
//!
//! The pulse-echo model works on the complex baseband signal (what a scanner has after
//! demodulation, before envelope detection). A reflector at depth `z_s` and lateral
//! position `x_s` adds, at image point `(x, z)`,
//!
//! ```text
//! a · g_lat(x − x_s) · g_ax(z − z_s) · exp(−i · 2k₀ · z_s)
//! ```
//!
//! with Gaussian lateral and axial point-spread functions whose widths follow the centre
//! frequency (σ_ax = 0.55 mm / f (MHz), σ_lat = 0.92 mm / f (MHz): at 5 MHz the classic
//! drawing's 0.9 px and 1.6 px at 0.1148 mm/px) and `k₀ = 2πf/c`. The steel sphere is a
//! specular reflector: its near surface is sampled in rings of polar angle α about the
//! beam axis, each ring weighted by the surface it covers, by a specular acceptance
//! `exp(−(α/α₀)²)` (only surface facing the probe sends its echo back), and by the
//! elevation beam profile; every reflector's echo is summed coherently, so the cap's
//! curvature shapes the echo through interference as it does in a scanner, and nothing
//! places "the echo" one radius above the centre by construction. Internal
//! reverberations (the comet tail) repeat every `2R · c_tissue / c_steel` of apparent
//! depth below the apex. The tissue's speckle, the ball's field and their sum are complex;
//! the image is the envelope, log-compressed and clipped to 8 bits. The truth records
//! where the cap echo's envelope peaks on the ball's axis ([`cap_profile`]).

use super::echo::{PulseEcho, C_STEEL, C_TISSUE};
use super::ultrasound::{
    complex_speckle, log_compress, tissue_echogenicity, Scene, UltrasoundConfig,
};
use crate::image::GrayImage;
use crate::rng::SplitMix64;

/// Reverberations drawn in a tail.
const TAIL_BOUNCES: usize = 12;
/// Polar rings and azimuth samples of the sphere's near surface.
const RINGS: usize = 24;
const AZIMUTHS: usize = 16;

/// Round-trip wavenumber `2k₀`, rad per mm of depth.
fn two_k0(p: &PulseEcho) -> f64 {
    2.0 * std::f64::consts::TAU * p.frequency_mhz / (C_TISSUE / 1000.0)
}

/// One ring of the sphere's near surface: its depth above the centre (mm), the lateral
/// offsets of its azimuth samples (mm), and each sample's weight for a ball `elev_mm`
/// off the image plane.
struct Ring {
    depth_above_mm: f64,
    lateral_mm: [f64; AZIMUTHS],
    weight: [f64; AZIMUTHS],
}

fn rings(p: &PulseEcho, radius_mm: f64, elev_mm: f64, beam_sigma_mm: f64) -> Vec<Ring> {
    let alpha_max = (3.0 * p.acceptance_rad).min(std::f64::consts::FRAC_PI_2);
    let da = alpha_max / RINGS as f64;
    let dphi = std::f64::consts::TAU / AZIMUTHS as f64;
    (0..RINGS)
        .map(|k| {
            let a = (k as f64 + 0.5) * da;
            let (sa, ca) = a.sin_cos();
            let spec = (-(a / p.acceptance_rad).powi(2)).exp() * sa * da * dphi;
            let mut lateral_mm = [0.0; AZIMUTHS];
            let mut weight = [0.0; AZIMUTHS];
            for j in 0..AZIMUTHS {
                let (sp, cp) = ((j as f64 + 0.5) * dphi).sin_cos();
                lateral_mm[j] = radius_mm * sa * cp;
                let e = elev_mm + radius_mm * sa * sp;
                weight[j] = spec * (-(e * e) / (2.0 * beam_sigma_mm * beam_sigma_mm)).exp();
            }
            Ring {
                depth_above_mm: radius_mm * ca,
                lateral_mm,
                weight,
            }
        })
        .collect()
}

/// The cap echo's complex baseband signal on the ball's axis (no tail, no speckle, no
/// noise, in the image plane), at depths `z` mm below the centre (negative: above),
/// unnormalised.
fn cap_on_axis(p: &PulseEcho, radius_mm: f64, beam_sigma_mm: f64, z: f64) -> (f64, f64) {
    let [s_ax, s_lat] = p.psf_mm();
    let k2 = two_k0(p);
    let (mut re, mut im) = (0.0, 0.0);
    for r in rings(p, radius_mm, 0.0, beam_sigma_mm) {
        let zs = -r.depth_above_mm;
        let lat: f64 = r
            .lateral_mm
            .iter()
            .zip(&r.weight)
            .map(|(x, w)| w * (-(x * x) / (2.0 * s_lat * s_lat)).exp())
            .sum();
        let a = lat * (-(z - zs).powi(2) / (2.0 * s_ax * s_ax)).exp();
        let (s, c) = (-k2 * zs).sin_cos();
        re += a * c;
        im += a * s;
    }
    (re, im)
}

/// Where the cap echo's envelope peaks on the ball's axis, as mm above the centre, and
/// the peak's (unnormalised) amplitude: a search at 0.5 µm steps over the near half.
pub fn cap_profile(p: &PulseEcho, radius_mm: f64, beam_sigma_mm: f64) -> (f64, f64) {
    let [s_ax, _] = p.psf_mm();
    let (lo, hi) = (-radius_mm - 4.0 * s_ax, -radius_mm * 0.5 + 4.0 * s_ax);
    let n = ((hi - lo) / 5e-4).ceil() as usize;
    let mut best = (0.0, -1.0);
    for i in 0..=n {
        let z = lo + (hi - lo) * i as f64 / n as f64;
        let (re, im) = cap_on_axis(p, radius_mm, beam_sigma_mm, z);
        let a = (re * re + im * im).sqrt();
        if a > best.1 {
            best = (-z, a);
        }
    }
    best
}

/// Renders one frame with the pulse-echo model.
pub fn render_pulse(
    scene: &Scene,
    config: &UltrasoundConfig,
    p: &PulseEcho,
    rng: &mut SplitMix64,
) -> GrayImage {
    let (w, h) = (scene.width, scene.height);
    let [ku, kv] = scene.mm_per_px;
    let [s_ax, s_lat] = p.psf_mm();
    let (mut re, mut im) = complex_speckle(w, h, [s_lat / ku, s_ax / kv], rng);
    // Speckle is the tissue's texture; the echo's own speckle multiplies by the same
    // field (normalised to unit RMS envelope: E|z|² = 4/π for unit mean).
    let speck_rms = (4.0 / std::f64::consts::PI).sqrt() as f32;
    let tissue = tissue_echogenicity(scene, config, p.background, p.dynamic_range_db);
    let gain: Vec<f32> = (0..h)
        .map(|y| {
            let cm = (y as f64 - 0.5 * h as f64) * kv / 10.0;
            10f64.powf(p.tgc_db_per_cm * cm / 20.0) as f32
        })
        .collect();

    let r = config.ball_radius_mm;
    let beam_sigma = scene.probe_thickness_mm / 4.0;
    let (_, peak) = cap_profile(p, r, beam_sigma);
    let cap_scale = 10f64.powf(p.gain_db / 20.0) / peak.max(1e-300);
    let k2 = two_k0(p);
    let rev_mm = 2.0 * r * C_TISSUE / C_STEEL;
    let bounces = if p.tail_db.is_some() { TAIL_BOUNCES } else { 0 };
    // The ball's field, added into (bre, bim).
    let mut bre = vec![0.0f32; w * h];
    let mut bim = vec![0.0f32; w * h];
    for b in &scene.balls {
        let (xc, zc) = (b.u * ku, b.v * kv);
        let reach_x = r + 4.0 * s_lat;
        let x0 = ((xc - reach_x) / ku).floor().max(0.0) as usize;
        let x1 = (((xc + reach_x) / ku).ceil().max(0.0) as usize).min(w - 1);
        let top = zc - r;
        let bottom = top + rev_mm * bounces as f64 + 4.0 * s_ax;
        let y0 = ((top - 4.0 * s_ax) / kv).floor().max(0.0) as usize;
        let y1 = ((bottom / kv).ceil().max(0.0) as usize).min(h - 1);
        if x0 > x1 || y0 > y1 {
            continue;
        }
        let cols: Vec<f64> = (x0..=x1).map(|x| x as f64 * ku - xc).collect();
        let rows: Vec<f64> = (y0..=y1).map(|y| y as f64 * kv).collect();
        // Each term: a lateral profile over `cols` times an axial one over `rows`.
        let mut add = |lat: &[f64], zs: f64, amp: f64| {
            let (s, c) = (-k2 * zs).sin_cos();
            for (iy, z) in rows.iter().enumerate() {
                let g = amp * (-(z - zs).powi(2) / (2.0 * s_ax * s_ax)).exp();
                if g < 1e-9 * amp.abs().max(1e-300) {
                    continue;
                }
                let row = (y0 + iy) * w;
                for (ix, l) in lat.iter().enumerate() {
                    let a = g * l;
                    bre[row + x0 + ix] += (a * c) as f32;
                    bim[row + x0 + ix] += (a * s) as f32;
                }
            }
        };
        for ring in rings(p, r, b.out_of_plane_mm, beam_sigma) {
            let lat: Vec<f64> = cols
                .iter()
                .map(|x| {
                    ring.lateral_mm
                        .iter()
                        .zip(&ring.weight)
                        .map(|(xs, wt)| wt * (-(x - xs).powi(2) / (2.0 * s_lat * s_lat)).exp())
                        .sum()
                })
                .collect();
            add(&lat, zc - ring.depth_above_mm, cap_scale);
        }
        if let Some(t) = p.tail_db {
            // Through the centre, so narrow, and weakened by the elevation like the cap.
            let elev = (-(b.out_of_plane_mm.powi(2)) / (2.0 * beam_sigma * beam_sigma)).exp();
            let mut amp = 10f64.powf(p.gain_db / 20.0) * 10f64.powf(t / 20.0) * elev;
            for k in 1..=bounces {
                let width = 0.35 * (1.0 - 0.04 * k as f64) * r / 2f64.sqrt();
                let sd = (s_lat * s_lat + width * width).sqrt();
                let norm = s_lat / sd;
                let lat: Vec<f64> = cols
                    .iter()
                    .map(|x| norm * (-(x * x) / (2.0 * sd * sd)).exp())
                    .collect();
                add(&lat, top + rev_mm * k as f64, amp);
                amp *= 10f64.powf(-p.tail_decay_db / 20.0);
            }
        }
    }
    let s = p.speckle as f32;
    let mut amp = vec![0.0f32; w * h];
    for i in 0..w * h {
        let g = gain[i / w];
        // The echo's speckle: (1 − s) + s·z/|z|_rms, complex.
        let (zr, zi) = (re[i] / speck_rms, im[i] / speck_rms);
        let (mr, mi) = (1.0 - s + s * zr, s * zi);
        let (er, ei) = (bre[i] * mr - bim[i] * mi, bre[i] * mi + bim[i] * mr);
        // Recorded tissue keeps its envelope (its own speckle and depth gain) and takes
        // the field's phase, so that the ball's echo interferes with it.
        let t = if tissue.recorded[i] {
            tissue.amp[i] / (re[i] * re[i] + im[i] * im[i]).sqrt().max(1e-12) / g
        } else {
            tissue.amp[i]
        };
        re[i] = g * (t * re[i] + er);
        im[i] = g * (t * im[i] + ei);
        amp[i] = (re[i] * re[i] + im[i] * im[i]).sqrt();
    }
    log_compress(&amp, w, h, p.dynamic_range_db, config.unit_grey)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// For a sphere, the specular echo comes from around its apex: over the family's
    /// frequencies, acceptances and radii the envelope peaks within 3 % of a radius of
    /// one radius above the centre (interference across the cap moves it a little).
    #[test]
    fn cap_echo_peaks_near_the_apex() {
        for mhz in [3.0, 5.0, 12.0] {
            for acceptance_rad in [0.1, 0.3, 0.8] {
                for r in [0.75, 1.0, 1.5] {
                    let p = PulseEcho {
                        frequency_mhz: mhz,
                        acceptance_rad,
                        ..PulseEcho::default()
                    };
                    let (above, peak) = cap_profile(&p, r, 2.25);
                    assert!(peak > 0.0);
                    assert!(
                        (above / r - 1.0).abs() < 0.03,
                        "{mhz} MHz, α₀ {acceptance_rad}, R {r}: {above} mm"
                    );
                }
            }
        }
    }
}
