//! The arithmetic of [`super::align`]'s search: the tracker's motion read between
//! samples, the line's fit to it, a golden-section and a grid search, the principal
//! axis, the motion's periods.

use crate::calibrate::stats::median;

use super::align::{STEP_S, TOLERANCE_S};

/// The tracker's position along the axis, linear between samples.
pub(super) struct Motion<'a> {
    pub(super) t: &'a [f64],
    pub(super) v: Vec<f64>,
}

impl Motion<'_> {
    pub(super) fn at(&self, x: f64) -> f64 {
        let k = self.t.partition_point(|&t| t <= x);
        if k == 0 {
            return self.v[0];
        }
        if k == self.t.len() {
            return self.v[k - 1];
        }
        let (t0, t1) = (self.t[k - 1], self.t[k]);
        let w = (x - t0) / (t1 - t0);
        self.v[k - 1] + w * (self.v[k] - self.v[k - 1])
    }
}

/// `row = a + b·position` over the frames: (r, a, b).
pub(super) fn fit(rows: &[f64], times: &[f64], motion: &Motion<'_>, lag: f64) -> (f64, f64, f64) {
    let n = rows.len() as f64;
    let (mut sx, mut sy, mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (&y, &t) in rows.iter().zip(times) {
        let x = motion.at(t - lag);
        sx += x;
        sy += y;
        sxx += x * x;
        syy += y * y;
        sxy += x * y;
    }
    let cxx = sxx - sx * sx / n;
    let cyy = syy - sy * sy / n;
    let cxy = sxy - sx * sy / n;
    if cxx <= 0.0 || cyy <= 0.0 {
        return (0.0, sy / n, 0.0);
    }
    let b = cxy / cxx;
    (
        (cxy / (cxx * cyy).sqrt()).clamp(-1.0, 1.0),
        (sy - b * sx) / n,
        b,
    )
}

pub(super) fn cost(rows: &[f64], times: &[f64], motion: &Motion<'_>, lag: f64) -> f64 {
    let r = fit(rows, times, motion, lag).0;
    1.0 - r * r
}

/// The squared residuals of `row = a + b·position` with `b` given, the offset fitted.
pub(super) fn offset_cost(
    rows: &[f64],
    times: &[f64],
    motion: &Motion<'_>,
    lag: f64,
    b: f64,
) -> f64 {
    let e: Vec<f64> = rows
        .iter()
        .zip(times)
        .map(|(y, t)| y - b * motion.at(t - lag))
        .collect();
    let m = e.iter().sum::<f64>() / e.len().max(1) as f64;
    e.iter().map(|v| (v - m).powi(2)).sum()
}

/// Golden-section search for the lowest `f` on `[lo, hi]`.
pub(super) fn minimise(f: impl Fn(f64) -> f64, mut lo: f64, mut hi: f64) -> f64 {
    let g = 0.5 * (5f64.sqrt() - 1.0);
    let mut a = hi - g * (hi - lo);
    let mut b = lo + g * (hi - lo);
    let (mut fa, mut fb) = (f(a), f(b));
    while hi - lo > TOLERANCE_S {
        if fa <= fb {
            hi = b;
            b = a;
            fb = fa;
            a = hi - g * (hi - lo);
            fa = f(a);
        } else {
            lo = a;
            a = b;
            fa = fb;
            b = lo + g * (hi - lo);
            fb = f(b);
        }
    }
    0.5 * (lo + hi)
}

/// The lowest point of a grid scan of `f` over `[lo, hi]`, refined.
pub(super) fn scan(f: &impl Fn(f64) -> f64, lo: f64, hi: f64) -> f64 {
    let n = ((hi - lo) / STEP_S).round().max(1.0) as usize;
    let at = |k: usize| lo + (hi - lo) * k as f64 / n as f64;
    let best = (0..=n)
        .map(|k| (k, f(at(k))))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(0, |b| b.0);
    minimise(f, at(best.saturating_sub(1)), at((best + 1).min(n)))
}

/// The principal axis of the positions (unit; its largest component positive).
pub(super) fn principal_axis(p: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let n = p.len().max(1) as f64;
    let mut mean = [0.0; 3];
    for q in p {
        for k in 0..3 {
            mean[k] += q[k] / n;
        }
    }
    let mut c = nalgebra::Matrix3::<f64>::zeros();
    for q in p {
        let d = nalgebra::Vector3::new(q[0] - mean[0], q[1] - mean[1], q[2] - mean[2]);
        c += d * d.transpose();
    }
    let e = c.symmetric_eigen();
    let k = e.eigenvalues.imax();
    let mut v = e.eigenvectors.column(k).into_owned();
    let big = v.iamax();
    if v[big] < 0.0 {
        v = -v;
    }
    (mean, [v.x, v.y, v.z])
}

/// Upward crossings of the mean (with hysteresis of 0.3 standard deviations) of the
/// position at the frames: where each motion period starts.
pub(super) fn period_starts(times: &[f64], x: &[f64]) -> Vec<f64> {
    let n = x.len().max(1) as f64;
    let mean = x.iter().sum::<f64>() / n;
    let sd = (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    let h = 0.3 * sd;
    let mut armed = false;
    let mut out = Vec::new();
    for i in 0..x.len() {
        if x[i] < mean - h {
            armed = true;
        } else if armed && x[i] >= mean && i > 0 {
            let w = (mean - x[i - 1]) / (x[i] - x[i - 1]);
            out.push(times[i - 1] + w.clamp(0.0, 1.0) * (times[i] - times[i - 1]));
            armed = false;
        }
    }
    out
}

pub(super) fn robust_sd(e: &[f64]) -> f64 {
    let abs: Vec<f64> = e.iter().map(|v| v.abs()).collect();
    1.4826 * median(&abs).unwrap_or(0.0)
}
