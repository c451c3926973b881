//! A small raster plot for the figures the commands write (no plotting dependency):
//! lines, dots, axes with tick labels in a built-in 5×7 font.

use crate::error::Result;

pub type Rgb = [u8; 3];
pub const BLACK: Rgb = [0, 0, 0];
pub const GREY: Rgb = [200, 200, 200];
pub const BLUE: Rgb = [31, 119, 180];
pub const RED: Rgb = [214, 39, 40];
pub const GREEN: Rgb = [44, 160, 44];

/// 5×7 glyphs, one byte per row, the low 5 bits from left (bit 4) to right (bit 0).
fn glyph(c: char) -> [u8; 7] {
    match c {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
        ',' => [0, 0, 0, 0, 0x0C, 0x04, 0x08],
        '-' => [0, 0, 0, 0x1F, 0, 0, 0],
        '+' => [0, 0x04, 0x04, 0x1F, 0x04, 0x04, 0],
        ':' => [0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '/' => [0, 0x01, 0x02, 0x04, 0x08, 0x10, 0],
        '=' => [0, 0, 0x1F, 0, 0x1F, 0, 0],
        '°' => [0x0C, 0x12, 0x12, 0x0C, 0, 0, 0],
        'θ' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x0E],
        'a' => [0, 0, 0x0E, 0x01, 0x0F, 0x11, 0x0F],
        'b' => [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x1E],
        'c' => [0, 0, 0x0E, 0x10, 0x10, 0x11, 0x0E],
        'd' => [0x01, 0x01, 0x0D, 0x13, 0x11, 0x11, 0x0F],
        'e' => [0, 0, 0x0E, 0x11, 0x1F, 0x10, 0x0E],
        'f' => [0x06, 0x09, 0x08, 0x1C, 0x08, 0x08, 0x08],
        'g' => [0, 0, 0x0F, 0x11, 0x0F, 0x01, 0x0E],
        'h' => [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x11],
        'i' => [0x04, 0, 0x0C, 0x04, 0x04, 0x04, 0x0E],
        'k' => [0x10, 0x10, 0x12, 0x14, 0x18, 0x14, 0x12],
        'l' => [0x0C, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'm' => [0, 0, 0x1A, 0x15, 0x15, 0x11, 0x11],
        'n' => [0, 0, 0x16, 0x19, 0x11, 0x11, 0x11],
        'o' => [0, 0, 0x0E, 0x11, 0x11, 0x11, 0x0E],
        'p' => [0, 0, 0x1E, 0x11, 0x1E, 0x10, 0x10],
        'q' => [0, 0, 0x0F, 0x11, 0x0F, 0x01, 0x01],
        'r' => [0, 0, 0x16, 0x19, 0x10, 0x10, 0x10],
        's' => [0, 0, 0x0E, 0x10, 0x0E, 0x01, 0x1E],
        't' => [0x08, 0x08, 0x1C, 0x08, 0x08, 0x09, 0x06],
        'u' => [0, 0, 0x11, 0x11, 0x11, 0x13, 0x0D],
        'v' => [0, 0, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'w' => [0, 0, 0x11, 0x11, 0x15, 0x15, 0x0A],
        'x' => [0, 0, 0x11, 0x0A, 0x04, 0x0A, 0x11],
        'y' => [0, 0, 0x11, 0x11, 0x0F, 0x01, 0x0E],
        'z' => [0, 0, 0x1F, 0x02, 0x04, 0x08, 0x1F],
        _ => [0; 7],
    }
}

/// An RGB canvas.
#[derive(Debug, Clone)]
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

impl Canvas {
    pub fn new(width: usize, height: usize) -> Self {
        Canvas {
            width,
            height,
            rgb: vec![255; width * height * 3],
        }
    }

    pub fn put(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    pub fn line(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, c: Rgb, thick: i64) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = (x0 + t * (x1 - x0), y0 + t * (y1 - y0));
            for dy in 0..thick {
                for dx in 0..thick {
                    self.put(
                        x.round() as i64 + dx - thick / 2,
                        y.round() as i64 + dy - thick / 2,
                        c,
                    );
                }
            }
        }
    }

    pub fn dot(&mut self, x: f64, y: f64, r: f64, c: Rgb) {
        let ri = r.ceil() as i64;
        for dy in -ri..=ri {
            for dx in -ri..=ri {
                if ((dx * dx + dy * dy) as f64) <= r * r {
                    self.put(x.round() as i64 + dx, y.round() as i64 + dy, c);
                }
            }
        }
    }

    /// Text with its top-left at `(x, y)`, glyphs scaled by `s`.
    pub fn text(&mut self, x: i64, y: i64, s: &str, c: Rgb, scale: i64) {
        for (k, ch) in s.chars().enumerate() {
            let ch = if ch.is_ascii_uppercase() {
                ch.to_ascii_lowercase()
            } else {
                ch
            };
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        for sy in 0..scale {
                            for sx in 0..scale {
                                self.put(
                                    x + (k as i64 * 6 + col) * scale + sx,
                                    y + row as i64 * scale + sy,
                                    c,
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    pub fn text_width(s: &str, scale: i64) -> i64 {
        s.chars().count() as i64 * 6 * scale
    }

    pub fn png(&self) -> Result<Vec<u8>> {
        crate::io::png::encode_rgb8(self.width, self.height, &self.rgb)
            .map_err(crate::error::Error::Invalid)
    }
}

/// A series to draw: points, colour, and whether they are joined or dotted.
#[derive(Debug, Clone)]
/// A series to chart; one with an empty label stays out of the legend.
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    pub color: Rgb,
    pub joined: bool,
}

/// "Nice" tick step for a span (1, 2 or 5 × 10^k).
fn tick_step(span: f64, target: usize) -> f64 {
    let raw = span / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    mag * if f < 1.5 {
        1.0
    } else if f < 3.5 {
        2.0
    } else if f < 7.5 {
        5.0
    } else {
        10.0
    }
}

fn label(v: f64, step: f64) -> String {
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    // No "-0" for a tick that is zero up to rounding.
    let v = if v.abs() < step * 1e-6 { 0.0 } else { v };
    format!("{v:.decimals$}")
}

/// Draws an x–y chart of the series with axes, ticks, a title and a legend.
pub fn chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    width: usize,
    height: usize,
) -> Canvas {
    let mut c = Canvas::new(width, height);
    let (left, right, top, bottom) = (90.0, 20.0, 50.0, 60.0);
    let pts = series.iter().flat_map(|s| s.points.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts {
        if x.is_finite() && y.is_finite() {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 - x0 < 1e-12 {
        x1 = x0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.08).max(1e-9);
    y0 -= pad;
    y1 += pad;
    let pw = width as f64 - left - right;
    let ph = height as f64 - top - bottom;
    let sx = |x: f64| left + (x - x0) / (x1 - x0) * pw;
    let sy = |y: f64| top + (1.0 - (y - y0) / (y1 - y0)) * ph;
    // Grid and ticks.
    let ys = tick_step(y1 - y0, 6);
    let mut t = (y0 / ys).ceil() * ys;
    while t <= y1 {
        c.line(left, sy(t), left + pw, sy(t), GREY, 1);
        let s = label(t, ys);
        c.text(
            left as i64 - 8 - Canvas::text_width(&s, 2),
            sy(t) as i64 - 7,
            &s,
            BLACK,
            2,
        );
        t += ys;
    }
    let xs = tick_step(x1 - x0, 8);
    let mut t = (x0 / xs).ceil() * xs;
    while t <= x1 + 1e-9 {
        c.line(sx(t), top, sx(t), top + ph, GREY, 1);
        let s = label(t, xs);
        c.text(
            sx(t) as i64 - Canvas::text_width(&s, 2) / 2,
            (top + ph) as i64 + 8,
            &s,
            BLACK,
            2,
        );
        t += xs;
    }
    c.line(left, top, left, top + ph, BLACK, 2);
    c.line(left, top + ph, left + pw, top + ph, BLACK, 2);
    for s in series {
        if s.joined {
            for w in s.points.windows(2) {
                c.line(sx(w[0].0), sy(w[0].1), sx(w[1].0), sy(w[1].1), s.color, 2);
            }
        } else {
            for &(x, y) in &s.points {
                c.dot(sx(x), sy(y), 3.0, s.color);
            }
        }
    }
    c.text(left as i64, 14, title, BLACK, 2);
    c.text(
        (left + pw / 2.0) as i64 - Canvas::text_width(x_label, 2) / 2,
        height as i64 - 24,
        x_label,
        BLACK,
        2,
    );
    c.text(8, 14 + 22, y_label, BLACK, 2);
    // Legend, top right.
    let mut ly = top as i64 + 10;
    for s in series.iter().filter(|s| !s.label.is_empty()) {
        let lw = Canvas::text_width(&s.label, 2);
        let lx = (left + pw) as i64 - lw - 40;
        if s.joined {
            c.line(
                lx as f64,
                ly as f64 + 7.0,
                lx as f64 + 24.0,
                ly as f64 + 7.0,
                s.color,
                3,
            );
        } else {
            c.dot(lx as f64 + 12.0, ly as f64 + 7.0, 4.0, s.color);
        }
        c.text(lx + 32, ly, &s.label, BLACK, 2);
        ly += 22;
    }
    c
}

/// Canvases one above the other (as wide as the widest; white where narrower).
pub fn stack(parts: &[Canvas]) -> Canvas {
    let width = parts.iter().map(|c| c.width).max().unwrap_or(0);
    let height = parts.iter().map(|c| c.height).sum();
    let mut out = Canvas::new(width, height);
    let mut top = 0;
    for c in parts {
        for y in 0..c.height {
            let src = &c.rgb[y * c.width * 3..(y + 1) * c.width * 3];
            let at = ((top + y) * width) * 3;
            out.rgb[at..at + src.len()].copy_from_slice(src);
        }
        top += c.height;
    }
    out
}
