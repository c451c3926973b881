//! Marker identities: which detection in a frame is which of its curve's balls — the
//! subset whose spacings match the curve's, ordered along it, or the previous frame's
//! markers followed (re-exported by [`crate::calibrate`]).

use nalgebra::Vector3;

use crate::calibrate::config::TRACK_GATE_PX;
use crate::calibrate::frames::{frame_geometry, FrameMarkers};
use crate::detect::markers::{Detection, Detector};
use crate::error::Result;
use crate::geometry::bracket_point;
use crate::recording::Dataset;

/// Assigns marker identities: among a frame's candidates the full set of a curve's
/// markers is the subset whose spacings match the curve's ([`select_curve`]), ordered
/// along the curve (the candidates' bracket-frame points projected on the direction from
/// marker 1 to the last marker); a frame without such a subset follows the previous
/// frame's identified markers within [`TRACK_GATE_PX`]. Nothing is invented: unmatched
/// markers stay `None`.
pub fn assign_identities(
    ds: &Dataset,
    detections: &[Vec<Detection>],
    detector: Detector,
) -> Result<Vec<FrameMarkers>> {
    let mut out: Vec<FrameMarkers> = Vec::with_capacity(ds.frames.len());
    for (i, dets) in detections.iter().enumerate() {
        let mut fm = frame_geometry(ds, i)?;
        let prev = out.last();
        assign_frame(&ds.meta, &mut fm, dets, prev, detector);
        out.push(fm);
    }
    Ok(out)
}

/// A subset of candidates is a curve's full set of markers when every one of its
/// pairwise distances differs from the curve's known one by at most this (mm). A rigid
/// chain keeps distances within the image plane, and an axial offset common to every
/// ball does not change them; a speckle blob or another structure in a ball's place
/// misses by millimetres. (Every pair, not their RMS: a false end marker swung about its
/// neighbour keeps that spacing and moves the others by about a millimetre each, which
/// an RMS over six pairs dilutes below one.)
pub const SPACING_TOLERANCE_MM: f64 = 1.0;

/// The curve's markers among `dets` (strongest first): a subset of as many candidates
/// as the curve has markers whose pairwise distances in the image plane (mm) match the
/// known ones within [`SPACING_TOLERANCE_MM`] (each pair), ordered along the curve; `None`
/// when there is none. The rig's markers are equally spaced along a line, so a set
/// shifted by one spacing (a false candidate beyond one end, a ball missed at the other)
/// fits as well as the true one: among the fitting subsets the one that keeps the
/// previous frame's identities (`prev`: each marker within [`TRACK_GATE_PX`] of where it
/// was, the closest in sum) wins; without a usable previous frame, the one of the
/// strongest candidates (summed score), then the best spacing.
pub fn select_curve(
    meta: &crate::recording::DatasetMeta,
    fm: &FrameMarkers,
    dets: &[Detection],
    prev: Option<&FrameMarkers>,
) -> Option<Vec<[f64; 2]>> {
    let g = &meta.image;
    let truth = meta.markers(fm.sequence);
    let n = truth.len();
    if n == 0 || dets.len() < n {
        return None;
    }
    let known: Vec<f64> = (0..n)
        .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
        .map(|(i, j)| (Vector3::from(truth[i]) - Vector3::from(truth[j])).norm())
        .collect();
    let dir = Vector3::from(truth[n - 1]) - Vector3::from(truth[0]);
    let along: Vec<f64> = dets
        .iter()
        .map(|d| bracket_point(&fm.image_to_bracket, g, d.u, d.v).dot(&dir))
        .collect();
    let [ku, kv] = g.mm_per_px;
    let mm = |a: &Detection, b: &Detection| ((a.u - b.u) * ku).hypot((a.v - b.v) * kv);
    // The previous frame's full set of identities, if there is one.
    let before: Option<Vec<[f64; 2]>> = prev
        .filter(|p| p.markers.len() == n)
        .and_then(|p| p.markers.iter().copied().collect());
    // (tracking distance if any, −summed score, spacing RMS, order): lowest wins.
    let mut best: Option<((f64, f64, f64), Vec<usize>)> = None;
    let mut pick: Vec<usize> = (0..n).collect();
    loop {
        let mut order = pick.clone();
        order.sort_by(|&a, &b| along[a].total_cmp(&along[b]));
        let mut k = 0;
        let (mut sq, mut worst) = (0.0, 0.0f64);
        for i in 0..n {
            for j in i + 1..n {
                let e = mm(&dets[order[i]], &dets[order[j]]) - known[k];
                sq += e * e;
                worst = worst.max(e.abs());
                k += 1;
            }
        }
        let rms = if k > 0 { (sq / k as f64).sqrt() } else { 0.0 };
        if worst <= SPACING_TOLERANCE_MM {
            let track = before.as_ref().map(|b| {
                let d: Vec<f64> = order
                    .iter()
                    .zip(b)
                    .map(|(&i, p)| (dets[i].u - p[0]).hypot(dets[i].v - p[1]))
                    .collect();
                if d.iter().all(|&x| x <= TRACK_GATE_PX) {
                    d.iter().sum::<f64>()
                } else {
                    f64::INFINITY
                }
            });
            let score: f64 = order.iter().map(|&i| dets[i].score).sum();
            let key = (track.unwrap_or(0.0), -score, rms);
            let better = best.as_ref().is_none_or(|(b, _)| {
                key.0
                    .total_cmp(&b.0)
                    .then(key.1.total_cmp(&b.1))
                    .then(key.2.total_cmp(&b.2))
                    .is_lt()
            });
            if better {
                best = Some((key, order));
            }
        }
        // The next n-subset in lexicographic order.
        let m = dets.len();
        let Some(i) = (0..n).rev().find(|&i| pick[i] < m - n + i) else {
            break;
        };
        pick[i] += 1;
        for j in i + 1..n {
            pick[j] = pick[j - 1] + 1;
        }
    }
    let (_, order) = best?;
    Some(order.iter().map(|&i| [dets[i].u, dets[i].v]).collect())
}

/// Detections ordered along the curve (their bracket-frame points projected on the
/// direction from marker 1 to the last marker).
fn order_along_curve(
    meta: &crate::recording::DatasetMeta,
    fm: &FrameMarkers,
    dets: &[Detection],
) -> Vec<[f64; 2]> {
    let truth = meta.markers(fm.sequence);
    let dir = Vector3::from(truth[truth.len() - 1]) - Vector3::from(truth[0]);
    let mut order: Vec<(f64, [f64; 2])> = dets
        .iter()
        .map(|d| {
            (
                bracket_point(&fm.image_to_bracket, &meta.image, d.u, d.v).dot(&dir),
                [d.u, d.v],
            )
        })
        .collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0));
    order.into_iter().map(|(_, p)| p).collect()
}

/// [`assign_identities`] for one frame: `prev` is the frame processed before it (used
/// only when it is the same sequence's previous frame). The paper's ORB extraction
/// ([`Detector::Orb`]) is kept as printed: a frame with exactly as many highlights as
/// markers is ordered along the curve without the spacing check.
pub fn assign_frame(
    meta: &crate::recording::DatasetMeta,
    fm: &mut FrameMarkers,
    dets: &[Detection],
    prev: Option<&FrameMarkers>,
    detector: Detector,
) {
    let prev = prev.filter(|p| p.sequence == fm.sequence && p.frame + 1 == fm.frame);
    let n = meta.markers(fm.sequence).len();
    let set = match detector {
        Detector::Markers => select_curve(meta, fm, dets, prev),
        Detector::Orb if dets.len() == n && n > 0 => Some(order_along_curve(meta, fm, dets)),
        Detector::Orb => None,
    };
    if let Some(set) = set {
        for (k, p) in set.into_iter().enumerate() {
            fm.markers[k] = Some(p);
        }
    } else if let Some(prev) = prev {
        // Greedy nearest pairs, closest first.
        let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
        for (di, d) in dets.iter().enumerate() {
            for (mi, m) in prev.markers.iter().enumerate() {
                if let Some(m) = m {
                    let dist = ((d.u - m[0]).powi(2) + (d.v - m[1]).powi(2)).sqrt();
                    if dist <= TRACK_GATE_PX {
                        pairs.push((dist, di, mi));
                    }
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut used = vec![false; dets.len()];
        for (_, di, mi) in pairs {
            if !used[di] && fm.markers.get(mi).is_some_and(|m| m.is_none()) {
                used[di] = true;
                fm.markers[mi] = Some([dets[di].u, dets[di].v]);
            }
        }
    }
    fm.detected = dets.len();
}
