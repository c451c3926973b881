//! Tests of [`super`] (temporal::align).

use super::*;
use crate::temporal::{Clip, FrameLines, Line};

/// A line whose row follows an irregular motion 73 ms late (the tracker's positions
/// with 0.1 mm of noise), with a second, static line in every frame and a stronger
/// spurious one in every seventh: over 20 noise draws the lag within 0.5 ms, the
/// spurious frames' lines never chosen, the 95 % interval holding the truth in at
/// least 17 (measured: 37 of 40, errors 0.06 ms RMS).
#[test]
fn a_known_lag_is_found_past_other_lines() {
    let held = (0..20).filter(|&seed| one_draw(seed)).count();
    assert!(
        held >= 17,
        "the interval held the truth in {held} of 20 draws"
    );
}

fn one_draw(seed: u64) -> bool {
    let lag = 0.073;
    let x = |t: f64| 8.0 * (2.0 * std::f64::consts::PI * (t + 0.05 * t * t)).sin();
    let mut rng = crate::rng::SplitMix64::new(seed);
    let tracker = TrackerTrack {
        path: "tracker".into(),
        transform: "ProbeToReference".into(),
        made_from: String::new(),
        timestamps_s: (0..1200).map(|k| k as f64 / 60.0).collect(),
        positions_mm: (0..1200)
            .map(|k| {
                let t = k as f64 / 60.0;
                let e = 0.1 * rng.normal();
                [0.6 * (x(t) + e), 0.8 * (x(t) + e), 0.0]
            })
            .collect(),
        samples_total: 1200,
        samples_invalid: 0,
    };
    let frames = (0..500)
        .map(|i| {
            let t = 1.0 + i as f64 / 30.0 + 0.003 * ((i * 7 % 5) as f64 - 2.0);
            let row = 200.0 - 10.0 * x(t - lag);
            let mut lines = vec![
                Line {
                    y_middle: row,
                    slope: 0.0,
                    support: 100.0,
                    scanlines: 40,
                },
                Line {
                    y_middle: 50.0,
                    slope: 0.0,
                    support: 60.0,
                    scanlines: 40,
                },
            ];
            if i % 7 == 3 {
                lines.insert(
                    0,
                    Line {
                        y_middle: 400.0,
                        slope: 0.0,
                        support: 500.0,
                        scanlines: 40,
                    },
                );
            }
            FrameLines {
                index: i,
                timestamp_s: t,
                lines,
            }
        })
        .collect();
    let video = VideoLines {
        path: "video".into(),
        clip: Clip::whole(640, 480),
        frames,
        frames_total: 500,
        frames_invalid: 0,
    };
    let a = align(&video, &tracker, &Options::default()).unwrap();
    assert!((a.lag_s - lag).abs() < 5e-4, "{}", a.lag_s);
    assert!(a.correlation < -0.99, "{}", a.correlation);
    assert!((a.mm_per_row - 0.1).abs() < 2e-3, "{}", a.mm_per_row);
    assert_eq!(
        a.frames_used + a.frames_off_line + a.frames_outside_tracker,
        500
    );
    assert!(a.residual_rms_mm < 0.2, "{}", a.residual_rms_mm);
    assert!(a.frames_off_line <= 2, "{}", a.frames_off_line);
    assert!(a
        .signals
        .video_px
        .iter()
        .all(|y| (100.0..300.0).contains(y)));
    let [lo, hi] = a.interval_s.unwrap();
    lo <= lag && lag <= hi
}

/// A probe held still (its position varying by tracker noise alone) is refused,
/// saying how far it moved and what to do.
#[test]
fn a_still_probe_is_refused() {
    let tracker = TrackerTrack {
        path: "tracker".into(),
        transform: "ProbeToTracker".into(),
        made_from: String::new(),
        timestamps_s: (0..600).map(|k| k as f64 / 60.0).collect(),
        positions_mm: (0..600)
            .map(|k| [0.0, 0.01 * (k % 3) as f64, 0.0])
            .collect(),
        samples_total: 600,
        samples_invalid: 0,
    };
    let frames = (0..200)
        .map(|i| FrameLines {
            index: i,
            timestamp_s: 1.0 + i as f64 / 30.0,
            lines: vec![Line {
                y_middle: 100.0,
                slope: 0.0,
                support: 1.0,
                scanlines: 9,
            }],
        })
        .collect();
    let video = VideoLines {
        path: "video".into(),
        clip: Clip::whole(64, 64),
        frames,
        frames_total: 200,
        frames_invalid: 0,
    };
    let e = align(&video, &tracker, &Options::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("tracker") && e.contains("at least 2 mm"), "{e}");
}
