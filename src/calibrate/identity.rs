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
    // A frame follows only the one before it in its sequence ([`assign_frame`]): the
    // runs of consecutive frames are independent, and go on all cores.
    let n = detections.len();
    let follows = |i: usize| match (ds.frames.get(i - 1), ds.frames.get(i)) {
        (Some(a), Some(b)) => a.sequence == b.sequence && a.frame + 1 == b.frame,
        _ => false,
    };
    let starts: Vec<usize> = (0..n).filter(|&i| i == 0 || !follows(i)).collect();
    let runs: Vec<std::ops::Range<usize>> = starts
        .iter()
        .zip(starts.iter().skip(1).chain(std::iter::once(&n)))
        .map(|(&a, &b)| a..b)
        .collect();
    let assigned = crate::par::try_map(&runs, |run| {
        let mut out: Vec<FrameMarkers> = Vec::with_capacity(run.len());
        for i in run.clone() {
            let mut fm = frame_geometry(ds, i)?;
            assign_frame(&ds.meta, &mut fm, &detections[i], out.last(), detector);
            out.push(fm);
        }
        Ok(out)
    })?;
    Ok(assigned.into_iter().flatten().collect())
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
/// was, the closest in sum) wins; without one, [`pick_set`]'s rules (the markers on the
/// skin, the best spacing, then the strongest).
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
    // The previous frame's identities, if it has any (a ball it missed is not followed).
    let before: Option<&[Option<[f64; 2]>]> = prev
        .filter(|p| p.markers.len() == n && p.markers.iter().any(Option::is_some))
        .map(|p| p.markers.as_slice());
    // The candidates in their order along the curve (ties: the stronger first): a
    // subset's order is then its indices' order, and the search picks marker k among the
    // candidates after marker k − 1's, pruning as soon as a spacing misses.
    let mut sorted: Vec<usize> = (0..dets.len()).collect();
    sorted.sort_by(|&a, &b| along[a].total_cmp(&along[b]));
    let known_at = |i: usize, j: usize| known[i * n - i * (i + 1) / 2 + (j - i - 1)];
    let mut sets: Vec<Fitting> = Vec::new();
    // Squared distances first: a pair clearly outside the tolerance (by more than
    // rounding) is refused without the exact distance, which decides the rest.
    let sq_mm = |a: &Detection, b: &Detection| {
        let (du, dv) = ((a.u - b.u) * ku, (a.v - b.v) * kv);
        du * du + dv * dv
    };
    let fits = |order: &[usize], c: usize| {
        order.iter().enumerate().all(|(m, &o)| {
            let k = known_at(m, order.len());
            let d2 = sq_mm(&dets[o], &dets[c]);
            let (lo, hi) = (
                (k - SPACING_TOLERANCE_MM).max(0.0),
                k + SPACING_TOLERANCE_MM,
            );
            if d2 < lo * lo * (1.0 - 1e-9) || d2 > hi * hi * (1.0 + 1e-9) {
                return false;
            }
            (mm(&dets[o], &dets[c]) - k).abs() <= SPACING_TOLERANCE_MM
        })
    };
    increasing_subsets(&sorted, n, fits, |order| {
        // A full set: every pair within the tolerance.
        let mut sq = 0.0;
        for i in 0..n {
            for j in i + 1..n {
                sq += (mm(&dets[order[i]], &dets[order[j]]) - known_at(i, j)).powi(2);
            }
        }
        let pairs = n * (n - 1) / 2;
        let rms = if pairs > 0 {
            (sq / pairs as f64).sqrt()
        } else {
            0.0
        };
        let track = before.map(|b| {
            let d: Vec<f64> = order
                .iter()
                .zip(b)
                .filter_map(|(&i, p)| p.map(|p| (dets[i].u - p[0]).hypot(dets[i].v - p[1])))
                .collect();
            if d.iter().all(|&x| x <= TRACK_GATE_PX) {
                d.iter().sum::<f64>()
            } else {
                f64::INFINITY
            }
        });
        let score: f64 = order.iter().map(|&i| dets[i].score).sum();
        let depth = order.iter().map(|&i| dets[i].v).sum::<f64>() / n as f64;
        // A candidate where the previous frame had another of the curve's balls: the set
        // renames the balls (shifted by one spacing).
        let renames = before.is_some_and(|b| {
            order.iter().enumerate().any(|(k, &i)| {
                b.iter().enumerate().any(|(j, p)| {
                    j != k
                        && p.is_some_and(|p| {
                            (dets[i].u - p[0]).hypot(dets[i].v - p[1]) <= TRACK_GATE_PX
                        })
                })
            })
        });
        sets.push(Fitting {
            renames,
            track: track.unwrap_or(f64::INFINITY),
            depth,
            score,
            rms,
            order: order.to_vec(),
        });
    });
    let prev_depth = prev.and_then(|p| {
        let v: Vec<f64> = p.markers.iter().flatten().map(|m| m[1]).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    });
    let order = pick_set(sets, SKIN_BAND_RADII * meta.ball_radius_mm / kv, prev_depth)?;
    Some(order.iter().map(|&i| [dets[i].u, dets[i].v]).collect())
}

/// Calls `each` with every `n`-subset of `sorted` in its order whose every element is
/// accepted by `fits(chosen so far, candidate)`: a depth-first search that drops a branch
/// at its first refusal.
fn increasing_subsets(
    sorted: &[usize],
    n: usize,
    fits: impl Fn(&[usize], usize) -> bool,
    mut each: impl FnMut(&[usize]),
) {
    if n == 0 || sorted.len() < n {
        return;
    }
    let mut order: Vec<usize> = Vec::with_capacity(n);
    // Per depth, the next position of `sorted` to try.
    let mut next = vec![0usize; n];
    let mut depth = 0;
    loop {
        let mut found = false;
        while next[depth] + (n - depth) <= sorted.len() {
            let c = sorted[next[depth]];
            next[depth] += 1;
            if fits(&order, c) {
                order.push(c);
                found = true;
                break;
            }
        }
        if !found {
            if depth == 0 {
                return;
            }
            order.pop();
            depth -= 1;
        } else if depth + 1 < n {
            depth += 1;
            next[depth] = next[depth - 1];
        } else {
            each(&order);
            order.pop();
        }
    }
}

/// A subset of candidates that fits the curve's spacings.
struct Fitting {
    /// Whether it gives a ball the previous frame's identity of another.
    renames: bool,
    /// Summed distance to the previous frame's markers (∞ when one is beyond the gate,
    /// or without a previous frame).
    track: f64,
    /// Mean row of its candidates, pixels.
    depth: f64,
    /// Summed score.
    score: f64,
    /// Spacing RMS, mm.
    rms: f64,
    order: Vec<usize>,
}

/// A fitting set this many ball radii below another with none of its candidates lies
/// under the skin: two readings of the same balls (shifted by one spacing along a tilted
/// skin) share candidates and lie within it, the tissue's structures below it.
pub const SKIN_BAND_RADII: f64 = 2.0;

/// The curve's set among the fitting ones: the one that keeps the previous frame's
/// identities (least summed distance), when one does. Else, as the markers lie on the
/// skin and the tissue's structures below it, not a set lying more than `band_px` rows
/// below another fitting set with none of its candidates and at least half its summed
/// score (a tissue layer broken into streaks at the right spacing, under dimmer balls;
/// speckle that fits by chance above the balls is far weaker than they), nor one more
/// than `band_px` below the previous frame's markers (`prev_depth`, their mean row: balls
/// do not sink under the skin from one frame to the next), nor one that renames the
/// previous frame's balls (a set shifted by one spacing: a false candidate beyond one
/// end, a ball missed at the other; the frame then follows the previous one instead); of
/// those left the best spacing (the balls' spacings match to a tenth of a millimetre, a
/// false candidate's anywhere within [`SPACING_TOLERANCE_MM`]), then the strongest.
fn pick_set(sets: Vec<Fitting>, band_px: f64, prev_depth: Option<f64>) -> Option<Vec<usize>> {
    let by = |a: &&Fitting, b: &&Fitting| {
        a.track
            .total_cmp(&b.track)
            .then((-a.score).total_cmp(&-b.score))
            .then(a.rms.total_cmp(&b.rms))
    };
    if let Some(tracked) = sets.iter().filter(|s| s.track.is_finite()).min_by(by) {
        return Some(tracked.order.clone());
    }
    let under = |s: &Fitting| {
        sets.iter().any(|t| {
            t.depth + band_px < s.depth
                && 2.0 * t.score >= s.score
                && !t.order.iter().any(|i| s.order.contains(i))
        })
    };
    sets.iter()
        .filter(|s| !s.renames && prev_depth.is_none_or(|d| s.depth <= d + band_px))
        .filter(|s| !under(s))
        .min_by(|a, b| {
            a.rms
                .total_cmp(&b.rms)
                .then((-a.score).total_cmp(&-b.score))
        })
        .map(|s| s.order.clone())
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_subset_search_visits_each_subset_once_and_prunes() {
        // Accepting everything: all C(6, 3) = 20 subsets, in order, each increasing.
        let sorted: Vec<usize> = vec![4, 2, 0, 5, 1, 3];
        let mut seen = Vec::new();
        increasing_subsets(&sorted, 3, |_, _| true, |s| seen.push(s.to_vec()));
        assert_eq!(seen.len(), 20);
        assert_eq!(seen[0], vec![4, 2, 0]);
        assert_eq!(seen[19], vec![5, 1, 3]);
        let mut unique = seen.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), 20);
        // Refusing 0 after anything: only subsets where 0 comes first or not at all.
        let mut kept = 0;
        increasing_subsets(
            &sorted,
            3,
            |chosen, c| chosen.is_empty() || c != 0,
            |s| {
                assert!(!s[1..].contains(&0), "{s:?}");
                kept += 1;
            },
        );
        // C(5, 3) = 10 without 0, and 0 first with two of the three after it.
        assert_eq!(kept, 10 + 3);
        increasing_subsets(&sorted, 7, |_, _| true, |_| panic!("more than there are"));
        increasing_subsets(&sorted, 0, |_, _| true, |_| panic!("none asked"));
    }
}
