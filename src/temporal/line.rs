//! The flat reflector's line in one frame: the image sampled along vertical scanlines,
//! what stays still in every frame taken away, each scanline's strongest echoes, and the
//! straight lines through them that most echo supports (a consensus of pairs, then least
//! squares on the agreeing echoes) — up to [`MAX_LINES`] a frame, strongest first, for
//! [`super`] to choose among by how the tracker moved.

use crate::image::GrayView;
use crate::rng::SplitMix64;

/// Scanlines across the clip (PLUS samples 40; more keep a short or broken line).
pub const SCANLINES: usize = 64;
/// Columns averaged into one scanline (speckle averaged across, not along, the beam).
const BAND: usize = 5;
/// Echoes kept per scanline.
const PEAKS: usize = 3;
/// Two echoes of a scanline closer than this (rows) are one.
const MIN_SEPARATION: usize = 6;
/// An echo is at least this share of its scanline's strongest, and of the frame's.
const SCANLINE_SHARE: f32 = 0.15;
const FRAME_SHARE: f32 = 0.1;
/// …and at least this many grey levels above what stays still.
const FLOOR: f32 = 4.0;
/// An echo within this many rows of a line supports it.
const TOLERANCE: f64 = 2.5;
/// A line is supported by at least this many scanlines.
pub const MIN_SCANLINES: usize = 5;
/// Lines kept per frame, and the share of the strongest's support a further one needs.
pub const MAX_LINES: usize = 3;
const SECOND_SHARE: f64 = 0.2;
/// Pairs tried per line.
const TRIALS: usize = 200;
/// Steeper than this (rows per column) is not the reflector (PLUS: ±70°, a line seen
/// nearly along the beam).
const MAX_SLOPE: f64 = 2.7;

/// The part of the frame searched, pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Clip {
    pub x: usize,
    pub y: usize,
    pub width: usize,
    pub height: usize,
}

impl Clip {
    /// The whole frame.
    pub fn whole(width: usize, height: usize) -> Self {
        Clip {
            x: 0,
            y: 0,
            width,
            height,
        }
    }

    /// The scanlines' columns (centre of each band), evenly across the clip.
    pub fn columns(&self) -> Vec<usize> {
        let n = SCANLINES.min(self.width.max(1));
        let half = BAND / 2;
        let lo = self.x + half.min(self.width.saturating_sub(1) / 2);
        let hi = (self.x + self.width).saturating_sub(1 + half).max(lo);
        (0..n)
            .map(|i| {
                if n == 1 {
                    (lo + hi) / 2
                } else {
                    lo + (hi - lo) * i / (n - 1)
                }
            })
            .collect()
    }

    /// The column the line's position is read at: the clip's middle (as PLUS reads it).
    pub fn middle(&self) -> f64 {
        self.x as f64 + 0.5 * self.width as f64
    }
}

/// A frame sampled: per scanline, per row of the clip, the band's mean grey level
/// (rounded to a byte: a recording's profiles are kept for the stillness below).
pub fn profiles(img: GrayView<'_>, clip: &Clip, columns: &[usize]) -> Vec<u8> {
    let mut out = vec![0u8; columns.len() * clip.height];
    let half = BAND / 2;
    for (s, &c) in columns.iter().enumerate() {
        let lo = c.saturating_sub(half).max(clip.x);
        let hi = (c + half).min(clip.x + clip.width - 1);
        let n = (hi - lo + 1) as u32;
        for r in 0..clip.height {
            let row = &img.data[(clip.y + r) * img.width..][lo..=hi];
            let sum: u32 = row.iter().map(|&v| v as u32).sum();
            out[s * clip.height + r] = ((sum + n / 2) / n) as u8;
        }
    }
    out
}

/// What stays still: per scanline and row, the lower quartile over the recording's frames
/// (a probe's ringdown, a fixed band; the moving reflector is in any one place in far
/// fewer than three frames in four).
pub fn stillness(profiles: &[Vec<u8>]) -> Vec<u8> {
    let Some(first) = profiles.first() else {
        return Vec::new();
    };
    let mut out = vec![0u8; first.len()];
    let mut hist = [0u32; 256];
    let q = profiles.len() / 4;
    for (i, o) in out.iter_mut().enumerate() {
        hist.fill(0);
        for p in profiles {
            hist[p[i] as usize] += 1;
        }
        let mut seen = 0u32;
        for (v, &h) in hist.iter().enumerate() {
            seen += h;
            if seen as usize > q {
                *o = v as u8;
                break;
            }
        }
    }
    out
}

/// One scanline's echo: its column, its row (sub-pixel, within the frame) and strength.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Echo {
    pub scanline: usize,
    pub x: f64,
    pub y: f64,
    pub strength: f64,
}

/// Each scanline's strongest echoes above what stays still: local maxima of the profile
/// less the stillness, smoothed along the beam ([1 2 1]), each placed at the centroid of
/// its run above half its height.
pub fn echoes(profile: &[u8], still: &[u8], clip: &Clip, columns: &[usize]) -> Vec<Echo> {
    let h = clip.height;
    let mut q = vec![0f32; profile.len()];
    for (i, v) in q.iter_mut().enumerate() {
        *v = (profile[i] as f32 - still.get(i).copied().unwrap_or(0) as f32).max(0.0);
    }
    let mut smooth = vec![0f32; q.len()];
    for s in 0..columns.len() {
        let line = &q[s * h..(s + 1) * h];
        let out = &mut smooth[s * h..(s + 1) * h];
        for r in 0..h {
            let a = line[r.saturating_sub(1)];
            let c = line[(r + 1).min(h - 1)];
            out[r] = 0.25 * (a + 2.0 * line[r] + c);
        }
    }
    let frame_max = smooth.iter().copied().fold(0f32, f32::max);
    let mut out = Vec::new();
    for (s, &col) in columns.iter().enumerate() {
        let line = &smooth[s * h..(s + 1) * h];
        let top = line.iter().copied().fold(0f32, f32::max);
        let floor = FLOOR.max(SCANLINE_SHARE * top).max(FRAME_SHARE * frame_max);
        let mut maxima: Vec<(usize, f32)> = (0..h)
            .filter(|&r| {
                let v = line[r];
                v >= floor && (r == 0 || line[r - 1] < v) && (r + 1 == h || line[r + 1] <= v)
            })
            .map(|r| (r, line[r]))
            .collect();
        maxima.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        let mut kept: Vec<(usize, f32)> = Vec::new();
        for m in maxima {
            if kept.len() == PEAKS {
                break;
            }
            if kept.iter().all(|k| k.0.abs_diff(m.0) >= MIN_SEPARATION) {
                kept.push(m);
            }
        }
        for (r, v) in kept {
            let half = 0.5 * v;
            let (mut lo, mut hi) = (r, r);
            while lo > 0 && line[lo - 1] > half {
                lo -= 1;
            }
            while hi + 1 < h && line[hi + 1] > half {
                hi += 1;
            }
            let (mut sw, mut swr) = (0f64, 0f64);
            for (k, &v) in line.iter().enumerate().take(hi + 1).skip(lo) {
                let w = (v - half) as f64;
                sw += w;
                swr += w * k as f64;
            }
            let y = if sw > 0.0 { swr / sw } else { r as f64 };
            out.push(Echo {
                scanline: s,
                x: col as f64,
                y: clip.y as f64 + y,
                strength: v as f64,
            });
        }
    }
    out
}

/// A line found in a frame: its row at the clip's middle column, its slope (rows per
/// column), the summed strength of its echoes and how many scanlines they are on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Line {
    pub y_middle: f64,
    pub slope: f64,
    pub support: f64,
    pub scanlines: usize,
}

/// For a line `y = a + m·x`, the strongest echo of each scanline within the tolerance.
fn supporters(echoes: &[Echo], a: f64, m: f64, scanlines: usize) -> Vec<Option<usize>> {
    let mut best: Vec<Option<usize>> = vec![None; scanlines];
    for (i, e) in echoes.iter().enumerate() {
        if (e.y - (a + m * e.x)).abs() <= TOLERANCE {
            let b = &mut best[e.scanline];
            if b.is_none_or(|j| echoes[j].strength < e.strength) {
                *b = Some(i);
            }
        }
    }
    best
}

fn support(echoes: &[Echo], chosen: &[Option<usize>]) -> (f64, usize) {
    let idx = chosen.iter().flatten();
    (idx.clone().map(|&i| echoes[i].strength).sum(), idx.count())
}

/// Strength-weighted least squares `y = a + m·x` through the chosen echoes.
fn least_squares(echoes: &[Echo], chosen: &[Option<usize>]) -> Option<(f64, f64)> {
    let (mut sw, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for &i in chosen.iter().flatten() {
        let e = echoes[i];
        let w = e.strength;
        sw += w;
        sx += w * e.x;
        sy += w * e.y;
        sxx += w * e.x * e.x;
        sxy += w * e.x * e.y;
    }
    let d = sw * sxx - sx * sx;
    if sw <= 0.0 || d.abs() <= 1e-9 * sw * sw {
        return None;
    }
    let m = (sw * sxy - sx * sy) / d;
    Some(((sy - m * sx) / sw, m))
}

/// The best-supported line through the echoes, refined; none when no line has
/// [`MIN_SCANLINES`] scanlines.
fn best_line(echoes: &[Echo], scanlines: usize, rng: &mut SplitMix64) -> Option<(f64, f64)> {
    if echoes.len() < 2 {
        return None;
    }
    let mut best: Option<(f64, f64, f64)> = None;
    for _ in 0..TRIALS {
        let i = (rng.uniform() * echoes.len() as f64) as usize % echoes.len();
        let j = (rng.uniform() * echoes.len() as f64) as usize % echoes.len();
        let (p, q) = (echoes[i], echoes[j]);
        if p.scanline == q.scanline {
            continue;
        }
        let m = (q.y - p.y) / (q.x - p.x);
        if m.abs() > MAX_SLOPE {
            continue;
        }
        let a = p.y - m * p.x;
        let (s, n) = support(echoes, &supporters(echoes, a, m, scanlines));
        if n >= MIN_SCANLINES && best.is_none_or(|b| s > b.2) {
            best = Some((a, m, s));
        }
    }
    let (mut a, mut m, _) = best?;
    for _ in 0..3 {
        let chosen = supporters(echoes, a, m, scanlines);
        match least_squares(echoes, &chosen) {
            Some((na, nm)) if nm.abs() <= MAX_SLOPE => (a, m) = (na, nm),
            _ => break,
        }
    }
    Some((a, m))
}

/// Up to [`MAX_LINES`] lines through a frame's echoes, strongest first: each found, its
/// echoes (and any within twice the tolerance) set aside, the next looked for.
/// Deterministic: the pairs are drawn from a stream seeded by `seed`.
pub fn lines(echoes: &[Echo], clip: &Clip, scanlines: usize, seed: u64) -> Vec<Line> {
    let mut rng = SplitMix64::new(seed);
    let mut left: Vec<Echo> = echoes.to_vec();
    let mut out: Vec<Line> = Vec::new();
    while out.len() < MAX_LINES {
        let Some((a, m)) = best_line(&left, scanlines, &mut rng) else {
            break;
        };
        let (s, n) = support(&left, &supporters(&left, a, m, scanlines));
        if n < MIN_SCANLINES || out.first().is_some_and(|f| s < SECOND_SHARE * f.support) {
            break;
        }
        out.push(Line {
            y_middle: a + m * clip.middle(),
            slope: m,
            support: s,
            scanlines: n,
        });
        left.retain(|e| (e.y - (a + m * e.x)).abs() > 2.0 * TOLERANCE);
    }
    out.sort_by(|a, b| b.support.total_cmp(&a.support));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::GrayImage;

    /// A tilted bright band, a static bright band and a dimmer echo at twice the depth:
    /// the strongest line found is the tilted one, within a tenth of a pixel of where it
    /// was drawn (its centre), its slope within 1e-3.
    #[test]
    fn the_strongest_line_is_found_where_it_was_drawn() {
        let (w, h) = (320, 240);
        let line = |x: f64| 80.0 + 0.1 * (x - 160.0);
        let mut img = GrayImage::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let d = y as f64 - line(x as f64);
                let e = 200.0 * (-0.5 * (d / 1.5).powi(2)).exp();
                let r = 60.0 * (-0.5 * ((y as f64 - 2.0 * line(x as f64)) / 1.5).powi(2)).exp();
                img.data[y * w + x] = (e + r).round().min(255.0) as u8;
            }
        }
        let clip = Clip::whole(w, h);
        let cols = clip.columns();
        let p = profiles((&img).into(), &clip, &cols);
        let still = vec![0u8; p.len()];
        let found = lines(&echoes(&p, &still, &clip, &cols), &clip, cols.len(), 1);
        assert!(found.len() >= 2, "{found:?}");
        let best = found[0];
        assert!((best.y_middle - 80.0).abs() < 0.1, "{best:?}");
        assert!((best.slope - 0.1).abs() < 1e-3, "{best:?}");
        assert!((found[1].y_middle - 160.0).abs() < 0.3, "{found:?}");
    }

    /// What is in every frame (a bright band at one depth) is taken away by the stillness;
    /// a line in a quarter of the frames at one place is not.
    #[test]
    fn what_stays_still_is_taken_away() {
        let frames: Vec<Vec<u8>> = (0..8)
            .map(|k| {
                let mut p = vec![10u8; 40];
                p[5] = 200;
                p[20 + k] = 250;
                p
            })
            .collect();
        let s = stillness(&frames);
        assert_eq!(s[5], 200);
        assert_eq!(s[20], 10);
        assert_eq!(s[30], 10);
    }
}
