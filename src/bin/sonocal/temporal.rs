//! `sonocal temporal`: the tracker's lag from a water-tank recording (docs/temporal.md).

use std::path::Path;

use serde_json::json;

use sonocal::temporal::{self, Alignment, Clip, Options, TrackerTrack, VideoLines};

/// What `temporal` reads and writes.
pub(super) struct TemporalArgs<'a> {
    pub video: &'a Path,
    pub tracker: Option<&'a Path>,
    pub probe_transform: Option<&'a str>,
    pub max_lag_s: f64,
    pub clip: Option<Clip>,
    pub json: Option<&'a Path>,
    pub figure: Option<&'a Path>,
}

fn ms(v: f64) -> String {
    format!("{:+.1} ms", v * 1e3)
}

/// The result file (docs/temporal.md, "Result").
pub(super) fn result_json(
    v: &VideoLines,
    t: &TrackerTrack,
    a: &Alignment,
    o: &Options,
) -> serde_json::Value {
    let c = v.clip;
    json!({
        "format": "sonocal-temporal/1",
        "lag_s": a.lag_s,
        "interval_s": a.interval_s,
        "plus_tracker_lag_s": -a.lag_s,
        "plus_tracker_lag_interval_s": a.interval_s.map(|[lo, hi]| [-hi, -lo]),
        "agreement": {
            "correlation": a.correlation,
            "residual_rms_mm": a.residual_rms_mm,
            "residual_max_mm": a.residual_max_mm,
            "mm_per_row": a.mm_per_row,
            "frames_used": a.frames_used,
        },
        "video": {
            "file": v.path.display().to_string(),
            "frames": v.frames_total,
            "invalid": v.frames_invalid,
            "without_line": a.frames_without_line,
            "off_line": a.frames_off_line,
            "outside_tracker": a.frames_outside_tracker,
            "clip": [c.x, c.y, c.width, c.height],
            "swing_rows": a.swing_rows,
        },
        "tracker": {
            "file": t.path.display().to_string(),
            "transform": t.transform,
            "made_from": t.made_from,
            "samples": t.samples_total,
            "invalid": t.samples_invalid,
            "axis": a.axis,
            "swing_mm": a.swing_mm,
        },
        "search": {
            "max_lag_s": o.max_lag_s,
            "profile": a.profile.iter().map(|(l, r)| [*l, *r]).collect::<Vec<_>>(),
        },
        "period_s": a.period_s,
        "periods": a.periods.iter().map(|p| json!({
            "start_s": p.start_s, "end_s": p.end_s, "frames": p.frames, "lag_s": p.lag_s,
        })).collect::<Vec<_>>(),
        "valleys": a.valleys.iter().map(|w| json!({
            "lag_s": w.lag_s, "correlation": w.correlation, "periods_preferring": w.periods_preferring,
        })).collect::<Vec<_>>(),
        "signals": {
            "timestamps_s": a.signals.timestamps_s,
            "video_row": a.signals.video_px,
            "tracker_mm_as_stamped": a.signals.tracker_mm_as_stamped,
            "tracker_mm_aligned": a.signals.tracker_mm_aligned,
        },
        "warnings": a.warnings,
    })
}

pub(super) fn cmd_temporal(args: &TemporalArgs<'_>) -> anyhow::Result<()> {
    let video = temporal::read_video(args.video, args.clip)?;
    let tracker = match args.tracker {
        Some(p) => temporal::read_tracker(p, args.probe_transform)?,
        None => temporal::read_tracker(args.video, args.probe_transform)?,
    };
    let opts = Options {
        max_lag_s: args.max_lag_s,
    };
    let a = temporal::align(&video, &tracker, &opts)?;
    println!(
        "temporal calibration: {} ({} frames, {} used) against {}'s {} ({}; {} samples)",
        video.path.display(),
        video.frames_total,
        a.frames_used,
        tracker.path.display(),
        tracker.transform,
        tracker.made_from,
        tracker.samples_total - tracker.samples_invalid
    );
    let interval = match a.interval_s {
        Some([lo, hi]) => format!(
            "95 % interval {} … {} over {} motion periods",
            ms(lo),
            ms(hi),
            a.periods.len()
        ),
        None => "no interval".to_string(),
    };
    println!(
        "lag {} ({interval}): the frames' timestamps are that late against the tracker's; dataset.json \"tracker_lag_s\": {:.4}",
        ms(a.lag_s),
        a.lag_s
    );
    println!("PLUS's TrackerLagSec: {}", ms(-a.lag_s));
    println!(
        "agreement: r = {:+.4}, residual {:.3} mm RMS (largest {:.3} mm) along the motion's axis; the probe moved {:.1} mm, the line {:.1} rows ({:.4} mm a row)",
        a.correlation, a.residual_rms_mm, a.residual_max_mm, a.swing_mm, a.swing_rows, a.mm_per_row
    );
    for v in a.valleys.iter().skip(1) {
        println!(
            "another valley: {} (r = {:+.3}; {} of {} periods prefer it)",
            ms(v.lag_s),
            v.correlation,
            v.periods_preferring,
            a.periods.len()
        );
    }
    for w in &a.warnings {
        eprintln!("warning: {w}");
    }
    if let Some(p) = args.json {
        super::write_json(p, &result_json(&video, &tracker, &a, &opts))?;
        println!("→ {}", p.display());
    }
    if let Some(p) = args.figure {
        let png = sonocal::report::figures::temporal_figure(&a).png()?;
        sonocal::io::write_atomic(p, &png)?;
        println!("→ {}", p.display());
    }
    Ok(())
}
