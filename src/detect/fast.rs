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

/// The 16 circle offsets as flat indices for a row stride.
fn offsets(stride: usize) -> [isize; 16] {
    CIRCLE.map(|(dx, dy)| dx as isize + dy as isize * stride as isize)
}

/// OpenCV's `cornerScore<16>`: the largest `t` for which the pixel is still a corner
/// (max over the 16 arcs of 9 of `max(min d, −max d)`, minus 1), where `d = I_c − I_k`.
#[inline]
pub fn corner_score(img: &[u8], at: usize, ofs: &[isize; 16]) -> i32 {
    let c = img[at] as i32;
    let mut d = [0i32; 16];
    for k in 0..16 {
        d[k] = c - img[(at as isize + ofs[k]) as usize] as i32;
    }
    let mut best = i32::MIN;
    for start in 0..16 {
        let mut mn = i32::MAX;
        let mut mx = i32::MIN;
        for k in 0..9 {
            let v = d[(start + k) & 15];
            mn = mn.min(v);
            mx = mx.max(v);
        }
        best = best.max(mn).max(-mx);
    }
    best - 1
}

/// Segment test: 9 contiguous circle pixels all brighter than `c + t` or all darker
/// than `c − t`.
#[inline]
fn is_corner(img: &[u8], at: usize, ofs: &[isize; 16], t: i32) -> bool {
    let c = img[at] as i32;
    let px = |k: usize| img[(at as isize + ofs[k]) as usize] as i32;
    // Quick rejection as OpenCV: of each opposite pair at least one must pass.
    let (hi, lo) = (c + t, c - t);
    let class = |v: i32| -> u8 { (if v > hi { 2 } else { 0 }) | (if v < lo { 1 } else { 0 }) };
    let mut d = class(px(0)) | class(px(8));
    if d == 0 {
        return false;
    }
    d &= class(px(2)) | class(px(10));
    d &= class(px(4)) | class(px(12));
    d &= class(px(6)) | class(px(14));
    if d == 0 {
        return false;
    }
    for (bit, test) in [(1u8, true), (2u8, false)] {
        if d & bit == 0 {
            continue;
        }
        let mut run = 0;
        for k in 0..25 {
            let v = px(k & 15);
            let pass = if test { v < lo } else { v > hi };
            if pass {
                run += 1;
                if run > 8 {
                    return true;
                }
            } else {
                run = 0;
            }
        }
    }
    false
}

/// FAST corners of `img` inside `3 ≤ x < w−3`, `3 ≤ y < h−3`, with non-maximum
/// suppression (a corner survives when its score is strictly greater than all 8
/// neighbours', non-corners counting 0). Sorted by (y, x) like OpenCV's scan.
pub fn detect(img: &GrayImage, threshold: i32, nonmax: bool) -> Vec<Corner> {
    let (w, h) = (img.width, img.height);
    if w < 7 || h < 7 {
        return Vec::new();
    }
    let t = threshold.clamp(0, 255);
    let ofs = offsets(w);
    let data = &img.data;
    let mut scores = vec![0u8; w * h];
    let mut corners = Vec::new();
    for y in 3..h - 3 {
        for x in 3..w - 3 {
            let at = y * w + x;
            if is_corner(data, at, &ofs, t) {
                let s = corner_score(data, at, &ofs).clamp(0, 255) as u8;
                scores[at] = s;
                corners.push(Corner { x: x as u32, y: y as u32, score: s });
            }
        }
    }
    if !nonmax {
        return corners;
    }
    corners.retain(|c| {
        let at = c.y as usize * w + c.x as usize;
        let s = scores[at];
        [at - w - 1, at - w, at - w + 1, at - 1, at + 1, at + w - 1, at + w, at + w + 1]
            .iter()
            .all(|&n| s > scores[n])
    });
    corners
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
            let ring: Vec<i32> = CIRCLE.iter().map(|&(dx, dy)| img.get((x as i32 + dx) as usize, (y as i32 + dy) as usize) as i32).collect();
            let arc = |pred: &dyn Fn(i32) -> bool| (0..16).any(|s| (0..9).all(|k| pred(ring[(s + k) % 16])));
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
                        if (dx, dy) != (0, 0) && score[(y as i32 + dy) as usize * w + (x as i32 + dx) as usize] >= s {
                            keep = false;
                        }
                    }
                }
                if keep {
                    out.push(Corner { x: x as u32, y: y as u32, score: s as u8 });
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
        assert_eq!(c, vec![Corner { x: 3, y: 3, score: 199 }]);
    }

    #[test]
    fn flat_image_has_no_corners() {
        let img = GrayImage { width: 16, height: 16, data: vec![77; 256] };
        assert!(detect(&img, 20, true).is_empty());
    }

    #[test]
    fn eight_contiguous_is_not_enough() {
        // Ring pixels 0..8 bright (8 of them), the rest equal to the centre.
        let mut img = GrayImage { width: 7, height: 7, data: vec![100; 49] };
        for &(dx, dy) in &CIRCLE[..8] {
            img.data[((3 + dy) * 7 + 3 + dx) as usize] = 200;
        }
        assert!(detect(&img, 20, false).is_empty());
        img.data[((3 + CIRCLE[8].1) * 7 + 3 + CIRCLE[8].0) as usize] = 200;
        assert_eq!(detect(&img, 20, false).len(), 1);
    }
}
