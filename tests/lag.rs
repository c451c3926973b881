//! The tracker–image lag over the simulator's rigs (issues #10, #22, #23): a probe held
//! still, lags past the local search, aliases, and a probe resting on the breast whose lag
//! the data barely show — found, or bounded by what the data cannot exclude.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use sonocal::calibrate::{calibrate, CalibrationConfig, Progress};
use sonocal::sim::{simulate, Fidelity, Scenario};

/// The estimated block of a result as the JSON has it.
fn lag_json(ds: &sonocal::Dataset, cal: &sonocal::calibrate::Calibration) -> serde_json::Value {
    sonocal::report::result_json(ds, cal)["estimated"]["lag_s"].clone()
}

/// A probe held still cannot show a lag: `identifiable: false` and no number, with the
/// reason (issue #10); the lags the data cannot exclude hold it, and so do the regions
/// that carry them (issue #23).
#[test]
fn still_probe_reports_lag_not_identifiable() {
    let cfg = Scenario::Still.config(Fidelity::Realistic, 2, 3);
    assert!(cfg.lag_s != 0.0, "the still rig has a lag to hide");
    let ds = simulate(&cfg, &|| {});
    let cal = calibrate(&ds, &CalibrationConfig::default(), &Progress::default()).expect("cal");
    let lag = &cal.estimated.as_ref().expect("estimated").lag_s;
    assert!(lag.estimated && !lag.identifiable, "{lag:?}");
    assert_eq!(lag.value, None);
    assert!(
        lag.reason
            .as_deref()
            .is_some_and(|r| r.contains("moves too little")),
        "{lag:?}"
    );
    let j = lag_json(&ds, &cal);
    assert_eq!(j["identifiable"], false);
    assert!(j["value"].is_null() && j["ci95"].is_null(), "{j}");
    assert_eq!(j["applied"], false);
    // What the data cannot exclude holds the truth (issue #23), and dataset.json gives no
    // lag: the regions carry that interval and hold the truth's rotations.
    assert!(lag_holds(lag, cfg.lag_s, 0.0), "{}", lag_line(lag));
    let cov = cal.truth.as_ref().and_then(|t| t.rotation_ci95_coverage);
    assert!(cov.is_some_and(|c| c >= 0.95), "coverage {cov:?}");
    assert!(
        cal.verdict
            .reasons
            .iter()
            .any(|r| r.contains("not identified")),
        "{:?}",
        cal.verdict
    );
}

/// A lag past the local search (±0.1 s) is found by the wide scan (±0.5 s): the scan's
/// valley within a grid step of the truth, and the fit there within its own 95 % interval
/// of it (applied when that interval is within the lag's resolution, as any lag, or at the
/// midpoint of what the data cannot exclude when that is closed and leaves out 0). One past
/// the scan runs the estimate to its bound: reported as not identified, naming the bound,
/// and not applied.
#[test]
fn lags_far_out_are_found_by_the_wide_scan() {
    for lag in [0.15, -0.3] {
        let mut cfg = Scenario::Lag.config(Fidelity::Realistic, 2, 3);
        cfg.lag_s = lag;
        let ds = simulate(&cfg, &|| {});
        let cal = calibrate(&ds, &CalibrationConfig::default(), &Progress::default()).expect("cal");
        let e = cal.estimated.as_ref().expect("estimated");
        let l = &e.lag_s;
        let scan = e.lag_scan.as_ref().expect("scanned");
        let chosen = scan.chosen_s.expect("a valley");
        let (fitted, hw) = (l.fitted.expect("fitted"), l.half_width.expect("interval"));
        eprintln!(
            "lag {lag}: scan {chosen} ({:?}), fitted {fitted} ± {hw}, identified {}",
            scan.alike_s, l.identifiable
        );
        assert!((chosen - lag).abs() <= scan.step_s, "{lag}: {scan:?}");
        assert!((fitted - lag).abs() <= hw, "{lag}: {l:?}");
        // Identified, its value; not identified but bounded by the score test to a closed
        // interval without 0, that interval's midpoint (issue #23), near the truth.
        assert_eq!(e.applied()[1], l.value.or(l.midpoint).unwrap_or(0.0));
        if let (Some(m), Some([lo, hi])) = (l.midpoint, l.not_excluded95) {
            assert!(lo <= lag && lag <= hi, "{lag}: {l:?}");
            assert!((m - lag).abs() <= (hi - lo) / 2.0, "{lag}: {l:?}");
        }
    }
    let mut cfg = Scenario::Lag.config(Fidelity::Realistic, 2, 3);
    cfg.lag_s = 0.7;
    let ds = simulate(&cfg, &|| {});
    let cal = calibrate(&ds, &CalibrationConfig::default(), &Progress::default()).expect("cal");
    let e = cal.estimated.as_ref().expect("estimated");
    let lag = &e.lag_s;
    assert!(!lag.identifiable && lag.value.is_none(), "{lag:?}");
    assert_eq!(lag.fitted, Some(lag.bounds[1]), "{lag:?}");
    let reason = lag.reason.as_deref().unwrap_or("");
    assert!(
        reason.contains("search bound") && reason.contains("+500.000 ms"),
        "{reason}"
    );
    assert_eq!(e.applied()[1], 0.0);
    let summary = sonocal::report::estimated_lines(e);
    assert!(
        summary.contains("not identified — the estimate runs to its search bound"),
        "{summary}"
    );
    assert_eq!(lag_json(&ds, &cal)["identifiable"], false);
}

/// A sweep of 2.5 Hz repeats every 0.4 s: lags 0.4 s apart fit alike. The valley nearest
/// the given lag is kept (here the true 50 ms) and the verdict says the lag is an alias's
/// choice; with every valley alike far from the given lag, the lag is not estimated.
#[test]
fn a_lag_alias_is_said() {
    let mut cfg = Scenario::Lag.config(Fidelity::Realistic, 2, 5);
    cfg.lag_s = 0.05;
    cfg.motion.sweep_hz = 2.5;
    let ds = simulate(&cfg, &|| {});
    let cal = calibrate(&ds, &CalibrationConfig::default(), &Progress::default()).expect("cal");
    let e = cal.estimated.as_ref().expect("estimated");
    let scan = e.lag_scan.as_ref().expect("scanned");
    eprintln!("alias: {:?}, chosen {:?}", scan.alike_s, scan.chosen_s);
    assert!(scan.alike_s.len() >= 2, "{scan:?}");
    assert!(
        scan.alike_s
            .iter()
            .any(|&l| (l - 0.45).abs() < 0.02 || (l + 0.35).abs() < 0.02),
        "{scan:?}"
    );
    let ci = e.lag_s.ci95.expect("identified");
    assert!(ci[0] <= 0.05 && 0.05 <= ci[1], "{:?}", e.lag_s);
    assert_eq!(
        cal.verdict.status,
        sonocal::calibrate::verdict::Status::Check
    );
    assert!(
        cal.verdict.reasons.iter().any(|r| r.contains("alias")),
        "{:?}",
        cal.verdict
    );
}

/// Whether a lag's report holds `truth` (s): identified within `tolerance` of it, or not
/// identified with the interval the data cannot exclude holding it. The report, for the
/// message.
fn lag_holds(lag: &sonocal::estimate::ParamEstimate, truth: f64, tolerance: f64) -> bool {
    match (lag.identifiable, lag.value, lag.not_excluded95) {
        (true, Some(v), _) => (v - truth).abs() <= tolerance,
        (false, _, Some([lo, hi])) => lo <= truth && truth <= hi,
        _ => false,
    }
}

fn lag_line(lag: &sonocal::estimate::ParamEstimate) -> String {
    let ms = |v: Option<f64>| v.map_or("—".into(), |v| format!("{:+.1}", v * 1e3));
    format!(
        "fitted {} ± {} ms, identified {}, not excluded {}",
        ms(lag.fitted),
        ms(lag.half_width),
        lag.identifiable,
        lag.not_excluded95.map_or("—".into(), |[a, b]| format!(
            "{:+.1} … {:+.1} ms",
            a * 1e3,
            b * 1e3
        ))
    )
}

/// Issue #23's bar: members whose probe rests on the breast (seeds 201–212 of
/// `--scenario resting`, not looked at before this test was written: lags 20–150 ms that
/// dataset.json does not give, the skin sliding under the probe with the breath or not at
/// all) — each lag within ±5 ms of the truth, or reported not identified with the interval
/// the data cannot exclude holding it. `--ignored`: ~2 min.
#[test]
#[ignore]
fn resting_probe_lags_are_found_or_bounded() {
    let mut held = 0;
    for seed in 201..=212u64 {
        let cfg = Scenario::Resting.config(Fidelity::Realistic, 2, seed);
        assert!((0.02..=0.15).contains(&cfg.lag_s), "{}", cfg.lag_s);
        let ds = simulate(&cfg, &|| {});
        assert_eq!(
            ds.meta.tracker_lag_known,
            sonocal::recording::LagKnown::Unknown,
            "the lag is the lab's unknown"
        );
        let cal = calibrate(&ds, &CalibrationConfig::default(), &Progress::default()).expect("cal");
        let lag = &cal.estimated.as_ref().expect("estimated").lag_s;
        let cov = cal.truth.as_ref().and_then(|t| t.rotation_ci95_coverage);
        let ok = lag_holds(lag, cfg.lag_s, 0.005);
        eprintln!(
            "resting {seed}: lag {:+.1} ms, slide {:.2} mm: {}; coverage {cov:?}{}",
            cfg.lag_s * 1e3,
            cfg.motion.slide_mm,
            lag_line(lag),
            if ok { "" } else { "  ← misses" }
        );
        held += ok as usize;
        if !lag.identifiable {
            assert!(
                lag.reason
                    .as_deref()
                    .is_some_and(|r| r.contains("cannot exclude")),
                "{seed}: {lag:?}"
            );
        }
    }
    assert_eq!(held, 12, "{held} of 12 lags held");
}

/// Issue #23's bar over noise: the rig (saturated caps, the frames 40 ms late and
/// not said so, the probe resting on the breast with the skin sliding ±1.6 mm and ±1.2°
/// under it with the breath, no wobble) drawn with 20 seeds: the lag's interval (the
/// fit's where identified, else what the data cannot exclude) holds the truth in ≥ 18.
/// `--ignored`: ~2 min.
#[test]
#[ignore]
fn a_resting_rigs_lag_interval_holds_over_noise_draws() {
    let mut held = 0;
    for seed in 1..=20u64 {
        let mut cfg = Scenario::Saturated.config(Fidelity::Realistic, 2, seed);
        cfg.lag_s = 0.040;
        cfg.motion.wobble_mm = 0.0;
        cfg.motion.wobble_rad = 0.0;
        cfg.motion.slide_mm = 1.6;
        cfg.motion.slide_rad = 1.2f64.to_radians();
        let ds = simulate(&cfg, &|| {});
        let cal = calibrate(&ds, &CalibrationConfig::default(), &Progress::default()).expect("cal");
        let lag = &cal.estimated.as_ref().expect("estimated").lag_s;
        let inside = match (lag.ci95, lag.not_excluded95) {
            (Some([lo, hi]), _) | (None, Some([lo, hi])) => lo <= 0.04 && 0.04 <= hi,
            _ => false,
        };
        let cov = cal.truth.as_ref().and_then(|t| t.rotation_ci95_coverage);
        eprintln!(
            "draw {seed}: {}; coverage {cov:?}{}",
            lag_line(lag),
            if inside { "" } else { "  ← misses" }
        );
        held += inside as usize;
    }
    eprintln!("the interval held the truth in {held} of 20 draws");
    assert!(held >= 18, "{held} of 20");
}
