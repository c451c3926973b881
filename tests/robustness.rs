//! Kernels against their slow references on arbitrary images, and the readers against
//! mutated input: results agree, nothing panics.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::Path;

mod common;

use common::image;
use proptest::prelude::*;
use sonocal::dataset::DatasetMeta;
use sonocal::detect::markers::{
    detect_markers, paper_orb_markers, reference_candidates, streak_peaks, streak_response,
    threshold_from_histogram, MarkerParams, Peak, StreakBoxes,
};
use sonocal::detect::{fast, orb};
use sonocal::io::dataset::{meta_json, parse_frames, parse_meta, parse_poses};

/// Streak peaks the slow way: every candidate of the whole `i64` map, sorted with a
/// stable sort, each kept unless a kept one's window (in `f64`) holds it.
fn peaks_the_slow_way(img: &sonocal::GrayImage, p: &MarkerParams, limit: usize) -> Vec<Peak> {
    let b = StreakBoxes::of(p);
    let den = b.denominator();
    let mut c = reference_candidates(img, &b, |h| {
        threshold_from_histogram(h, p.min_contrast) * den
    });
    c.sort_by(|a, q| {
        q.response
            .cmp(&a.response)
            .then((a.y, a.x).cmp(&(q.y, q.x)))
    });
    let mut kept: Vec<Peak> = Vec::new();
    for c in c {
        if kept.len() < limit
            && kept
                .iter()
                .all(|q| !b.within(c.x as f64 - q.x as f64, c.y as f64 - q.y as f64))
        {
            kept.push(c);
        }
    }
    kept
}

fn sorted(mut v: Vec<fast::Corner>) -> Vec<fast::Corner> {
    v.sort_by_key(|c| (c.y, c.x));
    v
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn fast_equals_reference_on_random_images(w in 7usize..90, h in 7usize..70, seed in any::<u64>(), blocky in any::<bool>(), t in 5i32..60) {
        let img = image(w, h, seed, blocky);
        prop_assert_eq!(sorted(fast::detect(&img, t, true)), sorted(fast::detect_reference(&img, t)));
    }

    /// Without suppression, in scan order; down to threshold 0, where a corner can
    /// score 0 and must still be listed.
    #[test]
    fn unsuppressed_fast_equals_reference(w in 7usize..90, h in 7usize..70, seed in any::<u64>(), blocky in any::<bool>(), t in 0i32..40) {
        let img = image(w, h, seed, blocky);
        prop_assert_eq!(fast::detect(&img, t, false), fast::detect_reference_unsuppressed(&img, t));
    }

    #[test]
    fn detectors_never_panic_on_arbitrary_images(w in 1usize..200, h in 1usize..160, seed in any::<u64>()) {
        let img = image(w, h, seed, seed % 2 == 0);
        let o = orb::detect_and_compute(&img, 50);
        prop_assert_eq!(o.keypoints.len(), o.descriptors.len());
        let m = detect_markers(&img, &MarkerParams::new(1.0, [0.1148, 0.1148], 4));
        prop_assert!(m.len() <= 4 && m.iter().all(|d| d.u.is_finite() && d.v.is_finite()));
        prop_assert!(paper_orb_markers(&img, 4, 20.0).len() <= 4);
    }

    /// The one-sweep candidates (`i32` lanes, doubled box sums, the binned histogram
    /// with its reciprocal) and the binned suppression against the whole map and the
    /// plain greedy loop: the same peaks in the same order, for boxes from the smallest
    /// to ones too large for the lanes.
    #[test]
    fn streak_peaks_equal_the_slow_way(w in 20usize..200, h in 12usize..150, seed in any::<u64>(), r in 0.5f64..40.0, limit in 1usize..80, contrast in 0u32..40) {
        let img = image(w, h, seed, seed % 3 == 0);
        let mut p = MarkerParams::new(r * 0.1148, [0.1148, 0.1148 * (0.7 + (seed % 7) as f64 * 0.1)], 4);
        p.min_contrast = contrast;
        prop_assert_eq!(streak_peaks(&img, &p, limit), peaks_the_slow_way(&img, &p, limit));
    }

    /// The streak response (running sums) against its definition: box sums pixel by pixel.
    #[test]
    fn streak_response_equals_brute_force_box_sums(w in 40usize..110, h in 28usize..80, seed in any::<u64>(), r in 2.0f64..9.0) {
        let img = image(w, h, seed, seed % 3 == 0);
        let p = MarkerParams::new(r * 0.1148, [0.1148, 0.1148], 4);
        let b = StreakBoxes::of(&p);
        let got = streak_response(&img, &b);
        let px = |x: usize, y: usize| img.data[y * w + x] as i64;
        let area = |x0: usize, x1: usize, y: usize| -> i64 {
            (y..y + b.tall).map(|yy| (x0..=x1).map(|xx| px(xx, yy)).sum::<i64>()).sum()
        };
        for y in 0..h {
            for x in 0..w {
                let inside = y >= b.lift && y < h - b.tall && x >= b.reach() && x < w - b.reach();
                let want = if b.fits(w, h) && inside {
                    let c = area(x - b.half, x + b.half, y);
                    let l = area(x - b.reach(), x - b.gap - 1, y);
                    let rr = area(x + b.gap + 1, x + b.reach(), y);
                    let above = area(x - b.half, x + b.half, y - b.lift);
                    c * b.flank_n() - (l.max(rr) * b.centre_n()).max(above * b.flank_n())
                } else {
                    0
                };
                prop_assert_eq!(got[y * w + x], want, "({}, {})", x, y);
            }
        }
    }

    #[test]
    fn meta_parser_never_panics(edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..6)) {
        let mut bytes = meta_json(&DatasetMeta::paper_default()).into_bytes();
        for (at, b) in edits {
            let i = at.index(bytes.len());
            bytes[i] = b;
        }
        let text = String::from_utf8_lossy(&bytes);
        let _ = parse_meta(Path::new("dataset.json"), &text);
    }

    #[test]
    fn csv_parsers_never_panic(edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..6)) {
        let poses = "sequence,timestamp_s,qw,qx,qy,qz,tx,ty,tz\n1,0.0,1,0,0,0,1,2,3\n1,0.1,1,0,0,0,1,2,3\n2,0.0,0.5822,-0.3791,0.7014,0.1651,224.74,-206.98,-2230.78\n";
        let frames = "sequence,frame,timestamp_s,file\n1,0,0.05,Cargo.toml\n1,1,0.06,Cargo.toml\n2,0,0.01,README.md\n";
        for text in [poses, frames] {
            let mut bytes = text.as_bytes().to_vec();
            for (at, b) in &edits {
                let i = at.index(bytes.len());
                bytes[i] = *b;
            }
            let t = String::from_utf8_lossy(&bytes);
            let _ = parse_poses(Path::new("poses.csv"), &t);
            let _ = parse_frames(Path::new(env!("CARGO_MANIFEST_DIR")), Path::new("frames.csv"), &t);
        }
    }
}

/// Boxes whose sums overflow `i32` lanes (a 128-pixel ball) take the whole map's path,
/// and agree with it; a frame's worth of pixels at the family's ball size too.
#[test]
fn streak_peaks_equal_the_slow_way_on_large_boxes_and_frames() {
    for (w, h, r, seed) in [
        (700, 300, 128.0, 3),
        (640, 480, 8.71, 5),
        (641, 479, 8.2, 6),
    ] {
        let img = image(w, h, seed, false);
        let p = MarkerParams::new(r * 0.1148, [0.1148, 0.1148], 16);
        assert_eq!(
            streak_peaks(&img, &p, 256),
            peaks_the_slow_way(&img, &p, 256),
            "{w}×{h}, radius {r} px"
        );
    }
}

/// The odd sizes the GPU parity tests will use too.
#[test]
fn fast_equals_reference_on_odd_sizes() {
    for (w, h) in [(37, 23), (641, 479)] {
        for blocky in [false, true] {
            let img = image(w, h, 17, blocky);
            assert_eq!(
                sorted(fast::detect(&img, 20, true)),
                sorted(fast::detect_reference(&img, 20)),
                "{w}×{h} blocky {blocky}"
            );
        }
    }
}
