//! The figures the command line writes as PNG: θ(t) over the cycle, the per-marker test
//! errors, a frame with its detections. Drawn with [`super::plot`]; uses the calibration's
//! results only.

use crate::calibrate::Calibration;
use crate::geometry::{describe_rotation, RotationMode};
use crate::recording::Dataset;

use super::plot;

/// θ(t) over the cycle, truth (lines) against solved (dots), one colour per cycle.
pub fn theta_figure(ds: &Dataset, cal: &Calibration) -> plot::Canvas {
    let colors = [plot::BLUE, plot::GREEN, [148, 103, 189], [140, 86, 75]];
    let mut series = Vec::new();
    let cycles = cal.phases.iter().map(|p| p.cycle + 1).max().unwrap_or(0);
    for c in 0..cycles {
        let color = colors[c as usize % colors.len()];
        if let Some(t) = &ds.truth {
            let pts = t
                .phases
                .iter()
                .filter(|p| p.cycle == c)
                .map(|p| {
                    (
                        p.phase as f64,
                        nalgebra::Vector3::from(p.rotation_vector)
                            .norm()
                            .to_degrees(),
                    )
                })
                .collect();
            series.push(plot::Series {
                label: format!("truth, cycle {c}"),
                points: pts,
                color,
                joined: true,
            });
        }
        let pts = cal
            .phases
            .iter()
            .filter(|p| p.cycle == c)
            .filter_map(|p| {
                let s = p.solution.as_ref()?;
                let (theta, _, rv) = describe_rotation(cal.config.rotation, &s.params);
                let deg = if cal.config.rotation == RotationMode::Unit {
                    theta
                } else {
                    nalgebra::Vector3::from(rv).norm()
                };
                Some((p.phase as f64, deg.to_degrees()))
            })
            .collect();
        let dot = if c == 0 { plot::RED } else { [255, 127, 14] };
        series.push(plot::Series {
            label: format!("solved, cycle {c}"),
            points: pts,
            color: dot,
            joined: false,
        });
    }
    plot::chart(
        "breast rotation θ(t) over the breathing cycle",
        "phase (frame within the cycle)",
        "θ (deg)",
        &series,
        960,
        540,
    )
}

/// Per-marker test errors (leave-one-phase-out): mean with a bar of ± one standard
/// deviation, curve C1's markers then C2's.
pub fn marker_error_figure(cal: &Calibration) -> plot::Canvas {
    let rows = &cal.evaluation.markers;
    let mut series = vec![plot::Series {
        label: "mean error, bar: +/- 1 std".into(),
        points: rows
            .iter()
            .enumerate()
            .map(|(k, r)| (k as f64 + 1.0, r.mean_error_mm))
            .collect(),
        color: plot::BLUE,
        joined: false,
    }];
    // Half a marker of room on either side (unlabelled, in the background's colour).
    let y = rows.first().map_or(0.0, |r| r.mean_error_mm);
    series.push(plot::Series {
        label: String::new(),
        points: vec![(0.5, y), (rows.len() as f64 + 0.5, y)],
        color: [255, 255, 255],
        joined: false,
    });
    for (k, r) in rows.iter().enumerate() {
        let x = k as f64 + 1.0;
        series.push(plot::Series {
            label: String::new(),
            points: vec![
                (x, (r.mean_error_mm - r.std_error_mm).max(0.0)),
                (x, r.mean_error_mm + r.std_error_mm),
            ],
            color: plot::BLUE,
            joined: true,
        });
    }
    plot::chart(
        "per-marker error, leave-one-phase-out (markers 1-4: curve C1, 5-8: C2)",
        "marker",
        "error (mm)",
        &series,
        960,
        540,
    )
}

/// A frame with its identified markers drawn (green rings, numbered) and, when known,
/// the true ball centres (red dots).
pub fn detections_figure(
    img: &crate::image::GrayImage,
    fm: &crate::calibrate::FrameMarkers,
    truth: Option<&[[f64; 2]]>,
) -> plot::Canvas {
    let mut c = plot::Canvas::new(img.width, img.height);
    for (px, &g) in c.rgb.chunks_exact_mut(3).zip(&img.data) {
        px.copy_from_slice(&[g, g, g]);
    }
    for (k, m) in fm.markers.iter().enumerate() {
        let Some([u, v]) = *m else { continue };
        for a in 0..48 {
            let (t0, t1) = (
                a as f64 / 48.0 * std::f64::consts::TAU,
                (a + 1) as f64 / 48.0 * std::f64::consts::TAU,
            );
            c.line(
                u + 12.0 * t0.cos(),
                v + 12.0 * t0.sin(),
                u + 12.0 * t1.cos(),
                v + 12.0 * t1.sin(),
                plot::GREEN,
                2,
            );
        }
        c.text(
            u as i64 + 14,
            v as i64 - 20,
            &format!("{}", k + 1),
            plot::GREEN,
            2,
        );
    }
    for &[u, v] in truth.unwrap_or(&[]) {
        c.dot(u, v, 2.5, plot::RED);
    }
    c.text(
        8,
        8,
        &format!(
            "sequence {} frame {}: detections (green), truth (red)",
            fm.sequence, fm.frame
        ),
        [255, 255, 0],
        2,
    );
    c
}

/// A temporal calibration's signals (each less its mean, over its standard deviation; the
/// line's row turned to run with the axis): above as stamped, below with the tracker read
/// at each frame's timestamp less the lag.
pub fn temporal_figure(a: &crate::temporal::Alignment) -> plot::Canvas {
    let s = &a.signals;
    let t0 = s.timestamps_s.first().copied().unwrap_or(0.0);
    let normal = |v: &[f64], sign: f64| -> Vec<f64> {
        let n = v.len().max(1) as f64;
        let m = v.iter().sum::<f64>() / n;
        let sd = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n)
            .sqrt()
            .max(1e-12);
        v.iter().map(|x| sign * (x - m) / sd).collect()
    };
    let series = |v: Vec<f64>, label: &str, color: plot::Rgb, joined: bool| plot::Series {
        label: label.to_string(),
        points: s
            .timestamps_s
            .iter()
            .zip(v)
            .map(|(t, y)| (t - t0, y))
            .collect(),
        color,
        joined,
    };
    let video = normal(&s.video_px, a.correlation.signum());
    let panel = |title: &str, tracker: &[f64], label: &str| {
        plot::chart(
            title,
            "frame timestamp (s from the first frame used)",
            "normalised position",
            &[
                series(normal(tracker, 1.0), label, plot::BLUE, true),
                series(video.clone(), "line in the video", plot::RED, false),
            ],
            1200,
            420,
        )
    };
    plot::stack(&[
        panel(
            "before: the tracker read at each frame's timestamp",
            &s.tracker_mm_as_stamped,
            "probe along its axis (tracker)",
        ),
        panel(
            &format!(
                "after: the tracker read at each frame's timestamp less the lag, {:+.1} ms (PLUS's TrackerLagSec {:+.1} ms)",
                a.lag_s * 1e3,
                -a.lag_s * 1e3
            ),
            &s.tracker_mm_aligned,
            "probe along its axis, aligned",
        ),
    ])
}
