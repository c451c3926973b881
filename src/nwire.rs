//! N-wire phantom calibration (Carbajal et al. 2013, the method of PLUS's fCal), the
//! comparison the paper's Table 4 quotes, run on real recordings.
//!
//! Per frame: the bright dots ([`detect_dots`]), the N patterns among the brightest
//! candidates (three collinear dots per N, the Ns' lines parallel), the middle wire's
//! point from the ratio of distances along each N, carried from the phantom frame into
//! the probe frame by the frame's tracker transforms. Over a recording: the
//! image-to-probe affine map that best sends each middle dot's pixel position to its
//! probe-frame point (least squares, outliers beyond mean + 3σ dropped and the fit
//! repeated), and PRE3D — the distance between the mapped dot and the point, mean ± std
//! over the lowest 95 %.

use nalgebra::{Matrix3, Matrix4, Vector3};

use crate::detect::dots::{detect_dots, Dot, DotParams};
use crate::error::{Error, Result};
use crate::image::GrayView;
use crate::io::mha::{FrameInfo, SequenceReader};
use crate::io::plus::{MeanStd, PlusConfig, Wire};

/// The dot parameters a configuration's `Segmentation` gives.
pub fn dot_params(cfg: &PlusConfig) -> DotParams {
    let s = &cfg.segmentation;
    DotParams::from_mm(
        s.opening_radius_mm,
        s.mm_per_px,
        s.threshold_percent,
        s.clip,
    )
}

/// One identified wire dot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WireDot {
    /// Pattern (N) index and wire index within it (0 first, 1 diagonal, 2 last).
    pub pattern: usize,
    pub wire: usize,
    pub u: f64,
    pub v: f64,
}

/// Three collinear candidates: indices ordered along the line, its angle (°, from the
/// image x axis, in (−90, 90]) and summed score.
#[derive(Debug, Clone, Copy)]
struct Line {
    idx: [usize; 3],
    angle_deg: f64,
    score: f64,
    mean_v: f64,
}

fn lines(c: &[Dot], cfg: &PlusConfig) -> Vec<Line> {
    let s = &cfg.segmentation;
    let tol_px = s.collinear_max_mm / s.mm_per_px;
    let mut out = Vec::new();
    for i in 0..c.len() {
        for j in i + 1..c.len() {
            for k in j + 1..c.len() {
                let t = [i, j, k];
                // The farthest pair are the ends; the third is the middle.
                let d = |a: usize, b: usize| (c[a].u - c[b].u).hypot(c[a].v - c[b].v);
                let pairs = [(i, j, k), (i, k, j), (j, k, i)];
                let Some(&(a, b, m)) = pairs
                    .iter()
                    .max_by(|x, y| d(x.0, x.1).total_cmp(&d(y.0, y.1)))
                else {
                    continue;
                };
                let len = d(a, b);
                if len <= 0.0 {
                    continue;
                }
                let (du, dv) = ((c[b].u - c[a].u) / len, (c[b].v - c[a].v) / len);
                let off = ((c[m].u - c[a].u) * dv - (c[m].v - c[a].v) * du).abs();
                if off > tol_px {
                    continue;
                }
                let mut angle = dv.atan2(du).to_degrees();
                if angle > 90.0 {
                    angle -= 180.0;
                } else if angle <= -90.0 {
                    angle += 180.0;
                }
                if angle < s.min_theta_deg || angle > s.max_theta_deg {
                    continue;
                }
                // Ordered by u (then v): first end, middle, last end.
                let mut ends = [a, b];
                ends.sort_by(|&x, &y| c[x].u.total_cmp(&c[y].u).then(c[x].v.total_cmp(&c[y].v)));
                out.push(Line {
                    idx: [ends[0], m, ends[1]],
                    angle_deg: angle,
                    score: t.iter().map(|&x| c[x].score).sum(),
                    mean_v: t.iter().map(|&x| c[x].v).sum::<f64>() / 3.0,
                });
            }
        }
    }
    out
}

/// Finds the configuration's N patterns among `dots` (brightest first): the
/// `max_candidates` brightest, every collinear triple, and the set of disjoint, parallel
/// lines (one per N) with the highest summed score. Lines are assigned to the patterns
/// from the top of the image down, in the configuration's order; along a line the first
/// wire is at the larger x for an `M…` image orientation (PLUS's marked side) and at the
/// smaller for `U…`. `None` when no such set exists.
pub fn find_patterns(
    dots: &[Dot],
    cfg: &PlusConfig,
    orientation: Option<&str>,
) -> Option<Vec<WireDot>> {
    let n = cfg.patterns.len();
    let cands = &dots[..dots.len().min(cfg.segmentation.max_candidates)];
    let mut ls = lines(cands, cfg);
    if ls.len() < n {
        return None;
    }
    ls.sort_by(|a, b| b.score.total_cmp(&a.score));
    let max_diff = cfg.segmentation.max_angle_difference_deg;
    let mut best: Option<(f64, Vec<usize>)> = None;
    let mut chosen: Vec<usize> = Vec::with_capacity(n);
    let mut budget = SEARCH_BUDGET;
    search(
        &ls,
        n,
        max_diff,
        0,
        0.0,
        &mut chosen,
        &mut best,
        &mut budget,
    );
    let (_, sel) = best?;
    let mut sel: Vec<Line> = sel.into_iter().map(|i| ls[i]).collect();
    sel.sort_by(|a, b| a.mean_v.total_cmp(&b.mean_v));
    let marked_right = !orientation.is_some_and(|o| o.starts_with('U'));
    let mut out = Vec::with_capacity(3 * n);
    for (p, l) in sel.iter().enumerate() {
        let order = if marked_right {
            [l.idx[2], l.idx[1], l.idx[0]]
        } else {
            l.idx
        };
        for (w, &i) in order.iter().enumerate() {
            out.push(WireDot {
                pattern: p,
                wire: w,
                u: cands[i].u,
                v: cands[i].v,
            });
        }
    }
    Some(out)
}

/// Lines the pattern search may look at in one frame: a frame full of collinear
/// speckle cannot stall the reader (the best set found by then is taken).
const SEARCH_BUDGET: usize = 1 << 21;

/// Depth-first choice of `n` disjoint, mutually parallel lines; lines are sorted by
/// score, so a branch stops once it cannot beat the best found.
#[allow(clippy::too_many_arguments)]
fn search(
    ls: &[Line],
    n: usize,
    max_diff: f64,
    from: usize,
    score: f64,
    chosen: &mut Vec<usize>,
    best: &mut Option<(f64, Vec<usize>)>,
    budget: &mut usize,
) {
    if chosen.len() == n {
        if best.as_ref().is_none_or(|(s, _)| score > *s) {
            *best = Some((score, chosen.clone()));
        }
        return;
    }
    for i in from..ls.len() {
        if *budget == 0 {
            return;
        }
        *budget -= 1;
        let left = (n - chosen.len()) as f64;
        if best
            .as_ref()
            .is_some_and(|(s, _)| score + left * ls[i].score <= *s)
        {
            return;
        }
        let l = &ls[i];
        let fits = chosen.iter().all(|&j| {
            let o = &ls[j];
            (o.angle_deg - l.angle_deg).abs() <= max_diff
                && o.idx.iter().all(|a| !l.idx.contains(a))
        });
        if fits {
            chosen.push(i);
            search(
                ls,
                n,
                max_diff,
                i + 1,
                score + l.score,
                chosen,
                best,
                budget,
            );
            chosen.pop();
        }
    }
}

/// The diagonal wire's point where the image line through an N's three dots `a` (first
/// wire), `b` (diagonal), `c` (last wire) crosses it, in the phantom frame: `b` divides
/// `ac` in the image as the crossing divides the line between the two parallel wires.
pub fn middle_point(n: &[Wire; 3], a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> Option<Vector3<f64>> {
    let ac = (c[0] - a[0]).hypot(c[1] - a[1]);
    if ac <= 0.0 {
        return None;
    }
    let r = (b[0] - a[0]).hypot(b[1] - a[1]) / ac;
    let d = (n[0].back - n[0].front).try_normalize(1e-12)?;
    let across = n[2].front - n[0].front;
    let e_vec = across - d * across.dot(&d);
    let dist = e_vec.norm();
    let e = e_vec.try_normalize(1e-12)?;
    let (f2, b2) = (n[1].front, n[1].back);
    let along = e.dot(&(b2 - f2));
    if along.abs() < 1e-12 {
        return None;
    }
    let s = (r * dist - e.dot(&(f2 - n[0].front))) / along;
    Some(f2 + (b2 - f2) * s)
}

/// Checks a configuration's Ns: each has its outer wires parallel and a diagonal that
/// crosses between them.
pub fn check_patterns(cfg: &PlusConfig) -> std::result::Result<(), String> {
    for (k, n) in cfg.patterns.iter().enumerate() {
        let d0 = (n[0].back - n[0].front).normalize();
        let d2 = (n[2].back - n[2].front).normalize();
        if d0.cross(&d2).norm() > 1e-3 {
            return Err(format!(
                "pattern {}: wires {} and {} are not parallel",
                k + 1,
                n[0].name,
                n[2].name
            ));
        }
        let across = n[2].front - n[0].front;
        let e = across - d0 * across.dot(&d0);
        if e.norm() < 1e-6 || e.dot(&(n[1].back - n[1].front)).abs() < 1e-9 {
            return Err(format!(
                "pattern {}: the diagonal {} does not cross between the outer wires",
                k + 1,
                n[1].name
            ));
        }
    }
    Ok(())
}

/// One middle-wire observation: its pixel position and its point in the probe frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MiddleObs {
    pub frame: usize,
    pub pattern: usize,
    pub image: [f64; 2],
    pub probe: Vector3<f64>,
}

/// What a recording gave.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    pub frames: usize,
    /// Frames marked INVALID (image or a needed transform), skipped.
    pub invalid: Vec<usize>,
    /// Frames where the Ns were not found.
    pub unrecognised: Vec<usize>,
    pub observations: Vec<MiddleObs>,
    /// Per frame, the identified dots (empty when skipped or unrecognised).
    pub dots: Vec<Vec<WireDot>>,
}

fn transform_of(info: &FrameInfo, name: &str) -> Option<Matrix4<f64>> {
    info.transform(name).filter(|t| t.ok).map(|t| t.to_matrix())
}

/// Reads a recording frame by frame: dots, Ns, middle-wire points in the probe frame.
pub fn observe(path: &std::path::Path, cfg: &PlusConfig) -> Result<Recording> {
    check_patterns(cfg).map_err(|m| Error::Invalid(format!("configuration: {m}")))?;
    let mut reader = SequenceReader::open(path)?;
    let orientation = reader.header().orientation.clone();
    let params = dot_params(cfg);
    let mut rec = Recording {
        frames: reader.header().frames,
        ..Recording::default()
    };
    // Frames are read in order and detected a batch at a time on all cores.
    let mut batch: Vec<crate::io::mha::SequenceFrame> = Vec::with_capacity(OBSERVE_BATCH);
    loop {
        batch.clear();
        while batch.len() < OBSERVE_BATCH {
            match reader.next_frame() {
                Some(f) => batch.push(f?),
                None => break,
            }
        }
        if batch.is_empty() {
            break;
        }
        let found = crate::par::map(&batch, |f| {
            f.info.image_ok.then(|| {
                let dots = detect_dots(GrayView::from(&f.image), &params);
                find_patterns(&dots, cfg, orientation.as_deref())
            })
        });
        for (f, wd) in batch.iter().zip(found) {
            place(path, cfg, &f.info, wd, &mut rec)?;
        }
    }
    Ok(rec)
}

/// Frames detected together in [`observe`] (about 8 MB of 820×616 frames).
const OBSERVE_BATCH: usize = 16;

/// Files one frame's identified dots (`None`: image INVALID; `Some(None)`: no Ns) and
/// its middle-wire observations.
fn place(
    path: &std::path::Path,
    cfg: &PlusConfig,
    info: &FrameInfo,
    wd: Option<Option<Vec<WireDot>>>,
    rec: &mut Recording,
) -> Result<()> {
    let i = info.index;
    let (probe, reference) = (
        transform_of(info, crate::io::convert::PROBE_TRANSFORM),
        transform_of(info, "ReferenceToTracker"),
    );
    let (Some(probe), Some(reference), Some(wd)) = (probe, reference, wd) else {
        rec.invalid.push(i);
        rec.dots.push(Vec::new());
        return Ok(());
    };
    let Some(tracker_to_probe) = probe.try_inverse() else {
        return Err(Error::file(
            path,
            format!("frame {i}: ProbeToTrackerTransform is singular"),
        ));
    };
    let Some(wd) = wd else {
        rec.unrecognised.push(i);
        rec.dots.push(Vec::new());
        return Ok(());
    };
    let phantom_to_probe = tracker_to_probe * reference * cfg.phantom_to_reference;
    for (p, n) in cfg.patterns.iter().enumerate() {
        let at = |w: usize| {
            wd.iter()
                .find(|d| d.pattern == p && d.wire == w)
                .map(|d| [d.u, d.v])
        };
        let (Some(a), Some(b), Some(c)) = (at(0), at(1), at(2)) else {
            continue;
        };
        if let Some(m) = middle_point(n, a, b, c) {
            let q = phantom_to_probe * m.push(1.0);
            rec.observations.push(MiddleObs {
                frame: i,
                pattern: p,
                image: b,
                probe: Vector3::new(q[0], q[1], q[2]),
            });
        }
    }
    rec.dots.push(wd);
    Ok(())
}

fn apply(m: &Matrix4<f64>, uv: [f64; 2]) -> Vector3<f64> {
    let p = m * nalgebra::Vector4::new(uv[0], uv[1], 0.0, 1.0);
    Vector3::new(p[0], p[1], p[2])
}

/// Least-squares affine image → probe map of `obs`: probe = A·(u, v, 1). The third
/// column (the image normal) is the unit normal of the first two scaled by their mean
/// length, so that the 4×4 matrix is invertible.
fn fit(obs: &[&MiddleObs]) -> Option<Matrix4<f64>> {
    let mut ata = Matrix3::<f64>::zeros();
    let mut atb = Matrix3::<f64>::zeros(); // columns: x, y, z targets
    for o in obs {
        let a = Vector3::new(o.image[0], o.image[1], 1.0);
        ata += a * a.transpose();
        for k in 0..3 {
            let mut col = atb.column_mut(k);
            col += a * o.probe[k];
        }
    }
    let sol = ata.lu().solve(&atb)?; // 3×3: row r = coefficient of (u, v, 1), column = target
    let cu = Vector3::new(sol[(0, 0)], sol[(0, 1)], sol[(0, 2)]);
    let cv = Vector3::new(sol[(1, 0)], sol[(1, 1)], sol[(1, 2)]);
    let t = Vector3::new(sol[(2, 0)], sol[(2, 1)], sol[(2, 2)]);
    let n = cu.cross(&cv).try_normalize(1e-15)? * (0.5 * (cu.norm() + cv.norm()));
    let mut m = Matrix4::identity();
    for r in 0..3 {
        m[(r, 0)] = cu[r];
        m[(r, 1)] = cv[r];
        m[(r, 2)] = n[r];
        m[(r, 3)] = t[r];
    }
    m.iter().all(|v| v.is_finite()).then_some(m)
}

/// The fitted map and what the fit kept.
#[derive(Debug, Clone)]
pub struct Fit {
    pub image_to_probe: Matrix4<f64>,
    pub used: usize,
    pub outliers: usize,
    pub iterations: usize,
}

/// Fits the image-to-probe map, dropping observations beyond mean + 3σ of the
/// residuals and refitting until none is dropped (at most 20 rounds).
pub fn calibrate(obs: &[MiddleObs]) -> Option<Fit> {
    let mut keep: Vec<&MiddleObs> = obs.iter().collect();
    let mut iterations = 0;
    loop {
        iterations += 1;
        if keep.len() < 4 {
            return None;
        }
        let m = fit(&keep)?;
        let res: Vec<f64> = keep
            .iter()
            .map(|o| (apply(&m, o.image) - o.probe).norm())
            .collect();
        let s = mean_std(&res);
        let cut = s.mean + 3.0 * s.std;
        let before = keep.len();
        let kept: Vec<&MiddleObs> = keep
            .iter()
            .zip(&res)
            .filter(|(_, &r)| r <= cut)
            .map(|(o, _)| *o)
            .collect();
        if kept.len() == before || iterations >= 20 {
            return Some(Fit {
                image_to_probe: m,
                used: before,
                outliers: obs.len() - before,
                iterations,
            });
        }
        keep = kept;
    }
}

/// Mean and sample standard deviation.
pub fn mean_std(v: &[f64]) -> MeanStd {
    let n = v.len() as f64;
    if v.is_empty() {
        return MeanStd {
            mean: f64::NAN,
            std: f64::NAN,
        };
    }
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    MeanStd {
        mean,
        std: var.sqrt(),
    }
}

/// PRE3D of `obs` under `m`: mean ± std of the lowest 95 % of the distances between
/// each mapped middle dot and its probe-frame point, mm.
pub fn pre3d(m: &Matrix4<f64>, obs: &[MiddleObs]) -> MeanStd {
    let mut e: Vec<f64> = obs
        .iter()
        .map(|o| (apply(m, o.image) - o.probe).norm())
        .collect();
    e.sort_by(f64::total_cmp);
    let keep = ((e.len() as f64) * 0.95).floor() as usize;
    mean_std(&e[..keep.max(1).min(e.len())])
}

/// How far two image-to-probe maps are apart: translation (mm) and the angle between
/// their rotations (°; each the nearest rotation to its column-normalised 3×3 part).
pub fn difference(a: &Matrix4<f64>, b: &Matrix4<f64>) -> (f64, f64) {
    let t = (a.fixed_view::<3, 1>(0, 3) - b.fixed_view::<3, 1>(0, 3)).norm();
    let rot = |m: &Matrix4<f64>| -> Matrix3<f64> {
        let mut r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        for mut c in r.column_iter_mut() {
            let n = c.norm();
            if n > 0.0 {
                c /= n;
            }
        }
        let svd = r.svd(true, true);
        match (svd.u, svd.v_t) {
            (Some(u), Some(vt)) => u * vt,
            _ => r,
        }
    };
    let (ra, rb) = (rot(a), rot(b));
    let c = (((ra.transpose() * rb).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    (t, c.acos().to_degrees())
}

/// Dots found against reference positions (PLUS's segmentation): the share of reference
/// points with a dot within `gate_px`, the share of dots matching none, and the median
/// offset of the matched.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DotAgreement {
    pub reference_points: usize,
    pub found: usize,
    pub detections: usize,
    pub extra: usize,
    pub found_fraction: f64,
    pub extra_fraction: f64,
    pub median_offset_px: f64,
    pub max_offset_px: f64,
}

/// Compares per-frame detections with per-frame reference points (same frame order).
pub fn agreement(
    detected: &[Vec<[f64; 2]>],
    reference: &[Vec<[f64; 2]>],
    gate_px: f64,
) -> DotAgreement {
    let (mut found, mut refs, mut dets, mut extra) = (0, 0, 0, 0);
    let mut offsets = Vec::new();
    for (d, r) in detected.iter().zip(reference) {
        refs += r.len();
        dets += d.len();
        let mut used = vec![false; d.len()];
        for q in r {
            let best = d
                .iter()
                .enumerate()
                .filter(|(j, _)| !used[*j])
                .map(|(j, p)| (j, (p[0] - q[0]).hypot(p[1] - q[1])))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((j, dist)) = best {
                if dist <= gate_px {
                    used[j] = true;
                    found += 1;
                    offsets.push(dist);
                }
            }
        }
        extra += used.iter().filter(|u| !**u).count();
    }
    offsets.sort_by(f64::total_cmp);
    let median = if offsets.is_empty() {
        f64::NAN
    } else {
        offsets[offsets.len() / 2]
    };
    DotAgreement {
        reference_points: refs,
        found,
        detections: dets,
        extra,
        found_fraction: found as f64 / refs.max(1) as f64,
        extra_fraction: extra as f64 / refs.max(1) as f64,
        median_offset_px: median,
        max_offset_px: offsets.last().copied().unwrap_or(f64::NAN),
    }
}
