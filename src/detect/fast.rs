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
    let data = &img.data;
    let mut scores = vec![0u8; w * h];
    let mut corners = Vec::new();
    let len = rx1 - rx0;
    // Scratch reused by every block (the ring walked 24 steps, sliding max/min of 2 and 4).
    let mut ring = [[0u8; BLOCK]; 24];
    let mut mx2 = [[0u8; BLOCK]; 22];
    let mut mn2 = [[0u8; BLOCK]; 22];
    let mut mx4 = [[0u8; BLOCK]; 20];
    let mut mn4 = [[0u8; BLOCK]; 20];
    for y in ry0..ry1 {
        let row0 = y * w + rx0;
        let starts = CIRCLE.map(|(dx, dy)| {
            ((y as isize + dy as isize) * w as isize + (rx0 as isize + dx as isize)) as usize
        });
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
            // The ring walked 24 steps: arcs start at 0..16 and span 9.
            for (k, r) in ring.iter_mut().enumerate() {
                *r = load(starts[k & 15]);
            }
            for k in 0..22 {
                for i in 0..BLOCK {
                    mx2[k][i] = ring[k][i].max(ring[k + 1][i]);
                    mn2[k][i] = ring[k][i].min(ring[k + 1][i]);
                }
            }
            for k in 0..20 {
                for i in 0..BLOCK {
                    mx4[k][i] = mx2[k][i].max(mx2[k + 2][i]);
                    mn4[k][i] = mn2[k][i].min(mn2[k + 2][i]);
                }
            }
            let mut a = [255u8; BLOCK];
            let mut b = [0u8; BLOCK];
            for s in 0..16 {
                for i in 0..BLOCK {
                    let arc_max = mx4[s][i].max(mx4[s + 4][i]).max(ring[s + 8][i]);
                    let arc_min = mn4[s][i].min(mn4[s + 4][i]).min(ring[s + 8][i]);
                    a[i] = a[i].min(arc_max);
                    b[i] = b[i].max(arc_min);
                }
            }
            for i in 0..n {
                if a[i] < lo[i] || b[i] > hi[i] {
                    let c = centre[i] as i32;
                    let best = (c - a[i] as i32).max(b[i] as i32 - c);
                    let s = (best - 1).clamp(0, 255) as u8;
                    let at = row0 + x0 + i;
                    scores[at] = s;
                    if !nonmax {
                        corners.push(Corner {
                            x: (rx0 + x0 + i) as u32,
                            y: y as u32,
                            score: s,
                        });
                    }
                }
            }
            x0 += n;
        }
    }
    if !nonmax {
        return corners;
    }
    // Suppression row by row over the score map (vectorised compares against the 8
    // neighbours), then the survivors in scan order.
    let mut kept = Vec::with_capacity(corners.len() / 3);
    let mut keep = vec![false; w];
    for y in ry0..ry1 {
        let (up, row, down) = (
            &scores[(y - 1) * w..y * w],
            &scores[y * w..(y + 1) * w],
            &scores[(y + 1) * w..(y + 2) * w],
        );
        let mut any = false;
        for x in rx0..rx1 {
            let c = row[x];
            let k = (c > row[x - 1])
                & (c > row[x + 1])
                & (c > up[x - 1])
                & (c > up[x])
                & (c > up[x + 1])
                & (c > down[x - 1])
                & (c > down[x])
                & (c > down[x + 1]);
            keep[x] = k;
            any |= k;
        }
        if any {
            for x in rx0..rx1 {
                if keep[x] {
                    kept.push(Corner {
                        x: x as u32,
                        y: y as u32,
                        score: row[x],
                    });
                }
            }
        }
    }
    kept
}

/// The slow obvious reference: the segment test and score straight from the definition.
pub fn detect_reference(img: &GrayImage, threshold: i32) -> Vec<Corner> {
    let (w, h) = (img.width, img.height);
    let mut score = vec![0i32; w * h];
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
                score[y * w + x] = best - 1;
            }
        }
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

    #[test]
    fn eight_contiguous_is_not_enough() {
        // Ring pixels 0..8 bright (8 of them), the rest equal to the centre.
        let mut img = GrayImage {
            width: 7,
            height: 7,
            data: vec![100; 49],
        };
        for &(dx, dy) in &CIRCLE[..8] {
            img.data[((3 + dy) * 7 + 3 + dx) as usize] = 200;
        }
        assert!(detect(&img, 20, false).is_empty());
        img.data[((3 + CIRCLE[8].1) * 7 + 3 + CIRCLE[8].0) as usize] = 200;
        assert_eq!(detect(&img, 20, false).len(), 1);
    }
}
