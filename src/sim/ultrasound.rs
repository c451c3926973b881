//! 8-bit B-mode frames of the phantom: Rayleigh speckle, log compression, a dark gel
//! layer, the skin line, and each 2 mm steel ball as a bright near-surface echo with
//! comet-tail reverberation and an acoustic shadow (docs/detector.md).
//!
//! Everything is built in linear echo amplitude and log-compressed at the end:
//! speckle is the envelope of a complex Gaussian field blurred by the system's
//! point-spread function (hence Rayleigh). In the classic drawing (the default) a ball
//! adds its echoes incoherently, as Gaussians along its near surface; the pulse-echo
//! model of [`super::pulse`] sums the sphere's reflectors coherently instead.

use crate::image::GrayImage;
use crate::rng::SplitMix64;

use std::sync::Arc;

use super::echo::{EchoModel, C_STEEL, C_TISSUE};
use super::tissue::{TissueBackground, TissuePlace};

/// Rendering parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct UltrasoundConfig {
    /// Point-spread function σ in pixels: lateral, axial.
    pub psf_px: [f64; 2],
    /// Log-compression dynamic range (dB) and the grey level of unit amplitude.
    pub dynamic_range_db: f64,
    pub unit_grey: f64,
    /// Echo amplitudes relative to the tissue's mean: gel, skin, fat, gland.
    pub gel: f64,
    pub skin: f64,
    pub fat: f64,
    pub gland: f64,
    /// A ball's near-surface echo amplitude and its reverberation decay per bounce.
    pub ball_echo: f64,
    pub reverb_decay: f64,
    pub reverb_count: usize,
    /// Tissue amplitude left in a ball's shadow.
    pub shadow: f64,
    /// The balls' true radius, mm (dataset.json's `ball_radius_mm` is the nominal one).
    pub ball_radius_mm: f64,
    /// How the balls' echoes are drawn (default: [`EchoModel::Classic`]).
    pub echo: EchoModel,
    /// Real B-mode tissue drawn below the skin line in place of the simulated fat and
    /// gland (`simulate --tissue`; default none).
    pub tissue: Option<Arc<TissueBackground>>,
}

impl Default for UltrasoundConfig {
    fn default() -> Self {
        UltrasoundConfig {
            psf_px: [1.6, 0.9],
            dynamic_range_db: 50.0,
            unit_grey: 120.0,
            gel: 0.03,
            skin: 2.2,
            fat: 0.45,
            gland: 0.9,
            ball_echo: 14.0,
            reverb_decay: 0.72,
            reverb_count: 12,
            shadow: 0.3,
            ball_radius_mm: 1.0,
            echo: EchoModel::Classic,
            tissue: None,
        }
    }
}

/// One ball as the frame sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BallInImage {
    /// Where the centre projects, pixels.
    pub u: f64,
    pub v: f64,
    /// Distance from the image plane, mm (inside the beam the echo weakens slowly).
    pub out_of_plane_mm: f64,
}

/// What one frame shows.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub width: usize,
    pub height: usize,
    pub mm_per_px: [f64; 2],
    pub probe_thickness_mm: f64,
    pub balls: Vec<BallInImage>,
    /// The skin line `v = a + b·u` (pixels).
    pub skin: (f64, f64),
    /// Where [`UltrasoundConfig::tissue`] lies in this frame (none without one).
    pub tissue: Option<TissuePlace>,
}

/// The tissue's echo amplitude of a frame, and which pixels are real tissue (their
/// speckle is recorded, not drawn).
pub(crate) struct Echogenicity {
    pub amp: Vec<f32>,
    pub recorded: Vec<bool>,
}

/// Tissue echogenicity (linear amplitude, before speckle) by depth below the skin line:
/// `above` over it (gel, or tissue), the skin line, fat, gland with a slow texture — or
/// the real tissue of [`UltrasoundConfig::tissue`], each grey level the envelope that
/// `dynamic_range_db` of compression draws at that grey, where [`Scene::tissue`] places
/// it; the balls' shadows below them.
pub(crate) fn tissue_echogenicity(
    scene: &Scene,
    config: &UltrasoundConfig,
    above: f64,
    dynamic_range_db: f64,
) -> Echogenicity {
    let (w, h) = (scene.width, scene.height);
    let [ku, _] = scene.mm_per_px;
    let r_u = config.ball_radius_mm / ku;
    let mut amp = vec![0.0f32; w * h];
    let mut recorded = vec![false; w * h];
    let real = config.tissue.as_deref().zip(scene.tissue).map(|(t, at)| {
        let lut = TissueBackground::amplitudes(dynamic_range_db, config.unit_grey);
        (t, lut, at)
    });
    // Per ball: the shadow's lateral profile per column (zero past ~2.6 radii).
    let shadow_cols: Vec<Vec<f32>> = scene
        .balls
        .iter()
        .map(|b| {
            (0..w)
                .map(|x| {
                    let du = (x as f64 - b.u) / (0.85 * r_u);
                    ((1.0 - config.shadow) * (-du * du * du * du).exp()) as f32
                })
                .collect()
        })
        .collect();
    // Gland texture sin(0.021 x + 0.013 y), by the angle-sum identity per row and column.
    let (sx, cx): (Vec<f64>, Vec<f64>) = (0..w).map(|x| (x as f64 * 0.021).sin_cos()).unzip();
    for y in 0..h {
        let yf = y as f64;
        let (sy, cy) = (yf * 0.013).sin_cos();
        for x in 0..w {
            let skin_v = scene.skin.0 + scene.skin.1 * x as f64;
            let d = yf - skin_v;
            let mut e = if d < 0.0 {
                above
            } else if let Some((t, lut, at)) = &real {
                recorded[y * w + x] = true;
                let g = t.grey(at, x as i64, y as i64);
                lut[g as usize] as f64
            } else if d < 40.0 {
                config.fat + (config.gland - config.fat) * smoothstep(25.0, 40.0, d)
            } else {
                config.gland * (1.0 + 0.15 * (sx[x] * cy + cx[x] * sy))
            };
            if (d - 1.5).abs() < 6.0 {
                e += config.skin * (-(d - 1.5) * (d - 1.5) / (2.0 * 1.3 * 1.3)).exp();
            }
            let mut e = e as f32;
            for (b, cols) in scene.balls.iter().zip(&shadow_cols) {
                if yf > b.v && cols[x] > 1e-4 {
                    let depth_in = ((yf - b.v) / 6.0).min(1.0) as f32;
                    e *= 1.0 - depth_in * cols[x];
                }
            }
            amp[y * w + x] = e;
        }
    }
    Echogenicity { amp, recorded }
}

/// The original drawing: each ball's cap echo as a Gaussian in envelope along the
/// sphere's near surface, column by column, and its comet tail, added incoherently to
/// the speckle.
pub(crate) fn render_classic(
    scene: &Scene,
    config: &UltrasoundConfig,
    rng: &mut SplitMix64,
) -> GrayImage {
    let (w, h) = (scene.width, scene.height);
    let speckle = speckle_field(w, h, config.psf_px, rng);
    let [ku, kv] = scene.mm_per_px;
    let r_u = config.ball_radius_mm / ku;
    let r_v = config.ball_radius_mm / kv;
    let tissue = tissue_echogenicity(scene, config, config.gel, config.dynamic_range_db);
    let mut amp = tissue.amp;
    for ((a, s), r) in amp.iter_mut().zip(&speckle).zip(&tissue.recorded) {
        if !r {
            *a *= s;
        }
    }

    // Each ball: the cap echo along the sphere's near surface, then its comet tail.
    let rev_px = 2.0 * config.ball_radius_mm * (C_TISSUE / C_STEEL) / kv;
    let beam_sigma = scene.probe_thickness_mm / 4.0;
    let [_, sa] = config.psf_px;
    for b in &scene.balls {
        let strength = config.ball_echo
            * (-(b.out_of_plane_mm * b.out_of_plane_mm) / (2.0 * beam_sigma * beam_sigma)).exp();
        let x0 = (b.u - 1.2 * r_u).floor().max(0.0) as usize;
        let x1 = ((b.u + 1.2 * r_u).ceil() as usize).min(w - 1);
        let top = b.v - r_v;
        let tail_end = top + rev_px * (config.reverb_count as f64 + 1.0);
        let y0 = (top - 4.0).floor().max(0.0) as usize;
        let y1 = ((tail_end + 4.0).ceil() as usize).min(h - 1);
        for x in x0..=x1 {
            let dx_mm = (x as f64 - b.u) * ku;
            let on_cap = dx_mm.abs() < config.ball_radius_mm;
            // Depth of the near surface under this column, and the specular falloff.
            let surf = if on_cap {
                b.v - (config.ball_radius_mm * config.ball_radius_mm - dx_mm * dx_mm).sqrt() / kv
            } else {
                top
            };
            let lateral = (-(dx_mm / (0.45 * config.ball_radius_mm)).powi(2)).exp();
            for y in y0..=y1 {
                let yf = y as f64;
                let mut a = 0.0;
                let dv = (yf - surf) / sa;
                a += lateral * (-0.5 * dv * dv).exp();
                let mut k_amp = 1.0;
                for k in 1..=config.reverb_count {
                    k_amp *= config.reverb_decay;
                    let width = 0.35 * (1.0 - 0.04 * k as f64);
                    let lat = (-(dx_mm / (width * config.ball_radius_mm)).powi(2)).exp();
                    let dv = (yf - (top + rev_px * k as f64)) / sa;
                    a += k_amp * lat * (-0.5 * dv * dv).exp();
                }
                let a = (a * strength) as f32;
                let i = y * w + x;
                amp[i] = (amp[i] * amp[i] + a * a).sqrt();
            }
        }
    }

    log_compress(&amp, w, h, config.dynamic_range_db, config.unit_grey)
}

/// Log compression to 8 bits: `unit_grey` at unit amplitude, `dynamic_range_db` over the
/// 255 grey levels, clipped at 0 and 255.
pub(crate) fn log_compress(
    amp: &[f32],
    w: usize,
    h: usize,
    dynamic_range_db: f64,
    unit_grey: f64,
) -> GrayImage {
    let dr = dynamic_range_db as f32;
    let floor_db = -(unit_grey as f32) / 255.0 * dr;
    let data = amp
        .iter()
        .map(|&a| {
            let db = 20.0 * a.max(1e-6).log10();
            (((db - floor_db) / dr * 255.0).round()).clamp(0.0, 255.0) as u8
        })
        .collect();
    GrayImage {
        width: w,
        height: h,
        data,
    }
}

pub(crate) fn smoothstep(a: f64, b: f64, x: f64) -> f64 {
    let t = ((x - a) / (b - a)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Envelope of a complex white field blurred by a separable Gaussian PSF, scaled to
/// unit mean. The PSF sums dozens of independent samples, so the blurred field is
/// Gaussian (central limit) even from uniform samples, and its envelope is Rayleigh.
fn speckle_field(w: usize, h: usize, psf: [f64; 2], rng: &mut SplitMix64) -> Vec<f32> {
    let (re, im, scale) = blurred_white_field(w, h, psf, rng);
    re.iter()
        .zip(&im)
        .map(|(a, b)| (a * a + b * b).sqrt() * scale)
        .collect()
}

/// The complex field whose envelope [`speckle_field`] is, scaled so that its envelope
/// has unit mean.
pub(crate) fn complex_speckle(
    w: usize,
    h: usize,
    psf: [f64; 2],
    rng: &mut SplitMix64,
) -> (Vec<f32>, Vec<f32>) {
    let (mut re, mut im, scale) = blurred_white_field(w, h, psf, rng);
    for v in re.iter_mut().chain(im.iter_mut()) {
        *v *= scale;
    }
    (re, im)
}

/// A complex white field blurred by the PSF, and the factor that gives its envelope
/// unit mean.
fn blurred_white_field(
    w: usize,
    h: usize,
    psf: [f64; 2],
    rng: &mut SplitMix64,
) -> (Vec<f32>, Vec<f32>, f32) {
    let mut re = vec![0.0f32; w * h];
    let mut im = vec![0.0f32; w * h];
    const INV: f32 = 1.0 / 4_294_967_296.0;
    for (a, b) in re.iter_mut().zip(im.iter_mut()) {
        let r = rng.next_u64();
        *a = (r as u32) as f32 * INV - 0.5;
        *b = ((r >> 32) as u32) as f32 * INV - 0.5;
    }
    let kx = gaussian_taps(psf[0]);
    let ky = gaussian_taps(psf[1]);
    for buf in [&mut re, &mut im] {
        blur_rows(buf, w, h, &kx);
        blur_cols(buf, w, h, &ky);
    }
    // Per component the blurred variance is (1/12)·Σk²; E|z| = s·√(π/2).
    let var: f32 =
        kx.iter().map(|k| k * k).sum::<f32>() * ky.iter().map(|k| k * k).sum::<f32>() / 12.0;
    let scale = 1.0 / (var.sqrt() * (std::f32::consts::PI / 2.0).sqrt());
    (re, im, scale)
}

fn gaussian_taps(sigma: f64) -> Vec<f32> {
    let r = (3.0 * sigma).ceil() as i64;
    (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect()
}

fn blur_rows(buf: &mut [f32], w: usize, h: usize, k: &[f32]) {
    let r = k.len() / 2;
    let mut padded = vec![0.0f32; w + 2 * r];
    for y in 0..h {
        let row = &mut buf[y * w..(y + 1) * w];
        // Clamp-to-edge padding, then a straight convolution.
        for (i, p) in padded.iter_mut().enumerate() {
            *p = row[i.saturating_sub(r).min(w - 1)];
        }
        for (x, out) in row.iter_mut().enumerate() {
            let win = &padded[x..x + k.len()];
            *out = win.iter().zip(k).map(|(a, b)| a * b).sum();
        }
    }
}

fn blur_cols(buf: &mut [f32], w: usize, h: usize, k: &[f32]) {
    let r = k.len() / 2;
    let src = buf.to_vec();
    for y in 0..h {
        let out = &mut buf[y * w..(y + 1) * w];
        out.fill(0.0);
        for (j, kj) in k.iter().enumerate() {
            let yy = (y + j).saturating_sub(r).min(h - 1);
            let row = &src[yy * w..(yy + 1) * w];
            for (o, s) in out.iter_mut().zip(row) {
                *o += kj * s;
            }
        }
    }
}
