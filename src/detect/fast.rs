//! FAST-9/16 corner detection with OpenCV's score and non-maximum suppression
//! (`../shared/ORB.md` §3; OpenCV `features2d/src/fast.cpp`, `fast_score.cpp`).
//!
//! Contract: the corner set and scores equal OpenCV's `FAST(img, kps, t, true)`
//! exactly (tested against OpenCV's output on the golden images).

use crate::image::GrayImage;

/// ORB's FAST threshold.
pub const FAST_THRESHOLD: i32 = 20;

/// Bresenham circle of radius 3, OpenCV's order: (dx, dy).
pub const CIRCLE: [(i32, i32); 16] = [
    (0, 3),
    (1, 3),
    (2, 2),
    (3, 1),
    (3, 0),
    (3, -1),
    (2, -2),
    (1, -3),
    (0, -3),
    (-1, -3),
    (-2, -2),
    (-3, -1),
    (-3, 0),
    (-3, 1),
    (-2, 2),
    (-1, 3),
];

/// A FAST corner: integer position and score.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Corner {
    pub x: u32,
    pub y: u32,
    pub score: u8,
}

/// Pixels per block of the row scan (fixed-size arrays the compiler vectorises).
const BLOCK: usize = 32;
// The suppression packs a block's survivors into a u32.
const _: () = assert!(BLOCK <= 32);

/// FAST corners of `img` inside `3 ≤ x < w−3`, `3 ≤ y < h−3`, with non-maximum
/// suppression (a corner survives when its score is strictly greater than all 8
/// neighbours', non-corners counting 0). Sorted by (y, x) like OpenCV's scan.
///
/// Blocks of `BLOCK` pixels of a row, all lanes at once, in 8-bit arithmetic. With
/// `A` the smallest over the 16 arcs of the arc's brightest ring pixel and `B` the
/// largest over the arcs of the arc's darkest ring pixel (sliding max/min over 9 by
/// doubling), a pixel is a dark-ring corner iff `A < I_c − t` and a bright-ring corner
/// iff `B > I_c + t` (the segment test), and its score is `max(I_c − A, B − I_c) − 1`
/// (OpenCV's `cornerScore`). A block is skipped outright unless some pixel has two
/// neighbouring cardinal ring pixels (0, 4, 8, 12) beyond the band: every 9-arc holds two.
pub fn detect(img: &GrayImage, threshold: i32, nonmax: bool) -> Vec<Corner> {
    detect_in(img, threshold, nonmax, (0, 0, img.width, img.height))
}

/// [`detect`] restricted to the rectangle `[x0, x1) × [y0, y1)` (clipped to the
/// detectable area). Pixels outside count as non-corners for the suppression, so a
/// corner on the rectangle's edge may survive where [`detect`] would drop it; inside a
/// one-pixel margin the result equals [`detect`]'s. ORB, which keeps only points 31 px
/// from the border, scans the rectangle 30 px in.
pub fn detect_in(
    img: &GrayImage,
    threshold: i32,
    nonmax: bool,
    rect: (usize, usize, usize, usize),
) -> Vec<Corner> {
    let (w, h) = (img.width, img.height);
    if w < 7 || h < 7 {
        return Vec::new();
    }
    let (rx0, ry0) = (rect.0.max(3), rect.1.max(3));
    let (rx1, ry1) = (rect.2.min(w - 3), rect.3.min(h - 3));
    if rx0 >= rx1 || ry0 >= ry1 {
        return Vec::new();
    }
    let t = threshold.clamp(0, 255) as u8;
    let mut corners = Vec::new();
    // Three rows of scores (0: not a corner), rolling: row y's suppression runs once
    // row y + 1 is scored. Rows outside the rectangle stay 0.
    let mut rows = [vec![0u8; w], vec![0u8; w], vec![0u8; w]];
    let mut has = [false; 3];
    let mut ring = Ring::default();
    for y in ry0..=ry1 {
        let cur = y % 3;
        rows[cur].fill(0);
        has[cur] = false;
        if y < ry1 {
            let all = (!nonmax).then_some(&mut corners);
            has[cur] = score_row(img, y, (rx0, rx1), t, &mut ring, &mut rows[cur], all);
        }
        let prev = (y + 2) % 3;
        if nonmax && y > ry0 && has[prev] {
            let up = &rows[(y + 1) % 3];
            suppress_row(up, &rows[prev], &rows[cur], y - 1, (rx0, rx1), &mut corners);
        }
    }
    corners
}

/// Scratch reused by every block: the ring walked 24 steps, sliding max/min of 2 and 4.
struct Ring {
    ring: [[u8; BLOCK]; 24],
    mx2: [[u8; BLOCK]; 22],
    mn2: [[u8; BLOCK]; 22],
    mx4: [[u8; BLOCK]; 20],
    mn4: [[u8; BLOCK]; 20],
}

impl Default for Ring {
    fn default() -> Self {
        Ring {
            ring: [[0; BLOCK]; 24],
            mx2: [[0; BLOCK]; 22],
            mn2: [[0; BLOCK]; 22],
            mx4: [[0; BLOCK]; 20],
            mn4: [[0; BLOCK]; 20],
        }
    }
}

impl Ring {
    /// With `ring` loaded (the circle walked 24 steps: arcs start at 0..16 and span 9),
    /// per lane `(A, B)`: the smallest over the arcs of the arc's largest ring pixel, and
    /// the largest of the arc's smallest (sliding max/min over 9 by doubling).
    #[inline]
    fn arc_extremes(&mut self) -> ([u8; BLOCK], [u8; BLOCK]) {
        for k in 0..22 {
            for i in 0..BLOCK {
                self.mx2[k][i] = self.ring[k][i].max(self.ring[k + 1][i]);
                self.mn2[k][i] = self.ring[k][i].min(self.ring[k + 1][i]);
            }
        }
        for k in 0..20 {
            for i in 0..BLOCK {
                self.mx4[k][i] = self.mx2[k][i].max(self.mx2[k + 2][i]);
                self.mn4[k][i] = self.mn2[k][i].min(self.mn2[k + 2][i]);
            }
        }
        let mut a = [255u8; BLOCK];
        let mut b = [0u8; BLOCK];
        for k in 0..16 {
            for i in 0..BLOCK {
                let arc_max = self.mx4[k][i]
                    .max(self.mx4[k + 4][i])
                    .max(self.ring[k + 8][i]);
                let arc_min = self.mn4[k][i]
                    .min(self.mn4[k + 4][i])
                    .min(self.ring[k + 8][i]);
                a[i] = a[i].min(arc_max);
                b[i] = b[i].max(arc_min);
            }
        }
        (a, b)
    }
}

/// Row `y`'s scores over `[x0, x1)` into `out` (which holds 0 elsewhere); whether any
/// pixel is a corner. With `all`, every corner is also pushed there in scan order
/// (a corner's score can be 0 when `t` is 0).
fn score_row(
    img: &GrayImage,
    y: usize,
    (rx0, rx1): (usize, usize),
    t: u8,
    s: &mut Ring,
    out: &mut [u8],
    mut all: Option<&mut Vec<Corner>>,
) -> bool {
    let (w, data) = (img.width, &img.data);
    let row0 = y * w + rx0;
    let starts = CIRCLE.map(|(dx, dy)| {
        ((y as isize + dy as isize) * w as isize + (rx0 as isize + dx as isize)) as usize
    });
    let len = rx1 - rx0;
    let mut found = 0u8;
    let mut x0 = 0;
    while x0 < len {
        let n = BLOCK.min(len - x0);
        let load = |start: usize| -> [u8; BLOCK] {
            match data[start + x0..].first_chunk::<BLOCK>() {
                Some(a) if n == BLOCK => *a,
                _ => {
                    let mut a = [0u8; BLOCK];
                    a[..n].copy_from_slice(&data[start + x0..start + x0 + n]);
                    a
                }
            }
        };
        let centre = load(row0);
        let mut hi = [0u8; BLOCK];
        let mut lo = [0u8; BLOCK];
        for i in 0..BLOCK {
            hi[i] = centre[i].saturating_add(t);
            lo[i] = centre[i].saturating_sub(t);
        }
        let card = [
            load(starts[0]),
            load(starts[4]),
            load(starts[8]),
            load(starts[12]),
        ];
        let mut any = 0u8;
        for i in 0..BLOCK {
            let b = |k: usize| card[k][i] > hi[i];
            let d = |k: usize| card[k][i] < lo[i];
            let pass = (b(0) & b(1))
                | (b(1) & b(2))
                | (b(2) & b(3))
                | (b(3) & b(0))
                | (d(0) & d(1))
                | (d(1) & d(2))
                | (d(2) & d(3))
                | (d(3) & d(0));
            any |= pass as u8;
        }
        if any == 0 {
            x0 += n;
            continue;
        }
        for (k, r) in s.ring.iter_mut().enumerate() {
            *r = load(starts[k & 15]);
        }
        let (a, b) = s.arc_extremes();
        // Branch-free: a corner's best side exceeds t ≥ 0, so the saturating
        // differences give max(I_c − A, B − I_c) exactly, and the score is that − 1.
        let mut score = [0u8; BLOCK];
        let mut corner = [false; BLOCK];
        for i in 0..BLOCK {
            corner[i] = (a[i] < lo[i]) | (b[i] > hi[i]);
            let best = centre[i]
                .saturating_sub(a[i])
                .max(b[i].saturating_sub(centre[i]));
            score[i] = if corner[i] { best.saturating_sub(1) } else { 0 };
            found |= corner[i] as u8;
        }
        out[rx0 + x0..rx0 + x0 + n].copy_from_slice(&score[..n]);
        if let Some(list) = all.as_deref_mut() {
            for i in (0..n).filter(|&i| corner[i]) {
                list.push(Corner {
                    x: (rx0 + x0 + i) as u32,
                    y: y as u32,
                    score: score[i],
                });
            }
        }
        x0 += n;
    }
    found != 0
}

/// Non-maximum suppression of row `y` (`row`, between `up` and `down`): a pixel
/// survives when its score is strictly above all 8 neighbours'. Blocks of `BLOCK`
/// pixels compared at once; the survivors in scan order.
fn suppress_row(
    up: &[u8],
    row: &[u8],
    down: &[u8],
    y: usize,
    (rx0, rx1): (usize, usize),
    out: &mut Vec<Corner>,
) {
    let mut x0 = rx0;
    while x0 < rx1 {
        let n = BLOCK.min(rx1 - x0);
        // Every pixel read lies in [x0 − 1, x0 + BLOCK + 1) ⊂ [rx0 − 1, w): rx1 ≤ w − 3.
        let win = |r: &[u8], dx: usize| -> [u8; BLOCK] {
            match r[x0 + dx - 1..].first_chunk::<BLOCK>() {
                Some(a) => *a,
                None => {
                    let mut a = [0u8; BLOCK];
                    let s = &r[x0 + dx - 1..];
                    a[..s.len()].copy_from_slice(s);
                    a
                }
            }
        };
        let c = win(row, 1);
        let (l, r) = (win(row, 0), win(row, 2));
        let (ul, u, ur) = (win(up, 0), win(up, 1), win(up, 2));
        let (dl, d, dr) = (win(down, 0), win(down, 1), win(down, 2));
        let mut mask = 0u32;
        for i in 0..BLOCK {
            let v = c[i];
            let keep = (v > l[i])
                & (v > r[i])
                & (v > ul[i])
                & (v > u[i])
                & (v > ur[i])
                & (v > dl[i])
                & (v > d[i])
                & (v > dr[i]);
            mask |= (keep as u32) << i;
        }
        if n < BLOCK {
            mask &= (1u32 << n) - 1;
        }
        while mask != 0 {
            let i = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            out.push(Corner {
                x: (x0 + i) as u32,
                y: y as u32,
                score: c[i],
            });
        }
        x0 += n;
    }
}

/// The slow obvious reference without suppression: every pixel that passes the segment
/// test, with its score, straight from the definition (scan order).
pub fn detect_reference_unsuppressed(img: &GrayImage, threshold: i32) -> Vec<Corner> {
    let (w, h) = (img.width, img.height);
    let mut out = Vec::new();
    if w < 7 || h < 7 {
        return out;
    }
    for y in 3..h - 3 {
        for x in 3..w - 3 {
            let c = img.get(x, y) as i32;
            let ring: Vec<i32> = CIRCLE
                .iter()
                .map(|&(dx, dy)| img.get((x as i32 + dx) as usize, (y as i32 + dy) as usize) as i32)
                .collect();
            let arc = |pred: &dyn Fn(i32) -> bool| {
                (0..16).any(|s| (0..9).all(|k| pred(ring[(s + k) % 16])))
            };
            if arc(&|v| v > c + threshold) || arc(&|v| v < c - threshold) {
                let best = (0..16)
                    .map(|s| {
                        let d: Vec<i32> = (0..9).map(|k| c - ring[(s + k) % 16]).collect();
                        let mn = *d.iter().min().unwrap_or(&0);
                        let mx = *d.iter().max().unwrap_or(&0);
                        mn.max(-mx)
                    })
                    .max()
                    .unwrap_or(0);
                out.push(Corner {
                    x: x as u32,
                    y: y as u32,
                    score: (best - 1).clamp(0, 255) as u8,
                });
            }
        }
    }
    out
}

/// The slow obvious reference: [`detect_reference_unsuppressed`], then a corner kept
/// when its score is above all 8 neighbours' (non-corners 0).
pub fn detect_reference(img: &GrayImage, threshold: i32) -> Vec<Corner> {
    let (w, h) = (img.width, img.height);
    let mut score = vec![0i32; w * h];
    for c in detect_reference_unsuppressed(img, threshold) {
        score[c.y as usize * w + c.x as usize] = c.score as i32;
    }
    let mut out = Vec::new();
    if w < 7 || h < 7 {
        return out;
    }
    for y in 3..h - 3 {
        for x in 3..w - 3 {
            let s = score[y * w + x];
            if s > 0 {
                let mut keep = true;
                for dy in -1i32..=1 {
                    for dx in -1i32..=1 {
                        if (dx, dy) != (0, 0)
                            && score[(y as i32 + dy) as usize * w + (x as i32 + dx) as usize] >= s
                        {
                            keep = false;
                        }
                    }
                }
                if keep {
                    out.push(Corner {
                        x: x as u32,
                        y: y as u32,
                        score: s as u8,
                    });
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bright_centre_on_dark_ring_is_a_corner() {
        // A 7×7 patch: one bright pixel in the middle of a dark square.
        let mut img = GrayImage::new(7, 7);
        img.data[3 * 7 + 3] = 200;
        let c = detect(&img, 20, true);
        assert_eq!(
            c,
            vec![Corner {
                x: 3,
                y: 3,
                score: 199
            }]
        );
    }

    #[test]
    fn flat_image_has_no_corners() {
        let img = GrayImage {
            width: 16,
            height: 16,
            data: vec![77; 256],
        };
        assert!(detect(&img, 20, true).is_empty());
    }

    /// A 7×7 image of grey 100 whose first `arc` ring pixels (OpenCV's order) are `value`.
    fn arc_image(arc: usize, value: u8) -> GrayImage {
        let mut img = GrayImage {
            width: 7,
            height: 7,
            data: vec![100; 49],
        };
        for &(dx, dy) in &CIRCLE[..arc] {
            img.data[((3 + dy) * 7 + 3 + dx) as usize] = value;
        }
        img
    }

    #[test]
    fn a_corner_scoring_zero_is_still_a_corner() {
        // Threshold 0, nine ring pixels one grey level above the centre: a corner whose
        // score (best difference − 1) is 0. Listed unsuppressed; never kept by the
        // suppression (it is not above its neighbours' 0).
        let img = arc_image(9, 101);
        let corner = Corner {
            x: 3,
            y: 3,
            score: 0,
        };
        assert_eq!(detect(&img, 0, false), vec![corner]);
        assert_eq!(detect_reference_unsuppressed(&img, 0), vec![corner]);
        assert!(detect(&img, 0, true).is_empty());
    }

    #[test]
    fn eight_contiguous_is_not_enough() {
        // Ring pixels 0..8 bright (8 of them), the rest equal to the centre.
        let mut img = arc_image(8, 200);
        assert!(detect(&img, 20, false).is_empty());
        img.data[((3 + CIRCLE[8].1) * 7 + 3 + CIRCLE[8].0) as usize] = 200;
        assert_eq!(detect(&img, 20, false).len(), 1);
    }
}
