//! Members of the family drawn on real B-mode tissue (`simulate --tissue`, the PLUS
//! recordings in tests/data/plus-tissue): the detector among tissue streaks as bright as a
//! dim ball, the per-phase regions' coverage on textures sonocal did not draw, and the
//! self-check that needs no truth.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::path::Path;
use std::sync::Arc;

use sonocal::calibrate::{calibrate, CalibrationConfig, Progress};
use sonocal::io::recordings::read_tissue;
use sonocal::sim::tissue::TissueBackground;
use sonocal::sim::{simulate, Fidelity, Scenario, SimConfig};

fn recording(name: &str) -> Arc<TissueBackground> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/plus-tissue")
        .join(name);
    Arc::new(read_tissue(&path).expect("tissue recording"))
}

/// What a member on tissue gave.
struct Row {
    name: String,
    recall: f64,
    rot_median: f64,
    /// Coverage of the 95 % regions, and with the phases' scatter term left out.
    coverage: f64,
    coverage_alone: f64,
    /// The self-check's ratio, and whether it warned.
    scatter_ratio: f64,
    warned: bool,
    /// Whether the regions carry a lag the data leave open (dataset.json does not give
    /// it, the data cannot fix it).
    lag_open: bool,
}

fn run(name: &str, cfg: &SimConfig) -> Row {
    let ds = simulate(cfg, &|| {});
    let cal = calibrate(&ds, &CalibrationConfig::default(), &Progress::default()).expect("cal");
    let t = cal.truth.as_ref().expect("truth evaluation");
    let sc = cal.uncertainty.as_ref().and_then(|u| u.scatter.as_ref());
    let e = cal.estimated.as_ref().expect("estimated");
    Row {
        name: name.into(),
        recall: t.recall,
        rot_median: t.rotation_error_deg_median.unwrap_or(f64::NAN),
        coverage: t.rotation_ci95_coverage.unwrap_or(0.0),
        coverage_alone: t.rotation_ci95_coverage_residuals_only.unwrap_or(0.0),
        scatter_ratio: sc.map_or(f64::NAN, |s| s.ratio),
        warned: cal.warnings.iter().any(|w| w.contains("scatter")),
        lag_open: e.lag_spread.is_some(),
    }
}

/// Members on both recordings (even seeds on the spine phantom, odd on the limb with its
/// bone), their rows printed, and the bars: recall ≥ 0.98, rotation median ≤ 0.25°; the
/// 95 % regions hold the truth in 0.90–0.99 of the phases where the lag is given, absent
/// or identified (at least 0.90 where the regions carry a lag the data leave open: they
/// then hold every lag not excluded, and a lag inside the interval is inside with room);
/// with the scatter term left out, every member below 0.8 is warned of by the self-check.
fn tissue_bars(seeds: &[u64]) {
    let (spine, limb) = (
        recording("SpinePhantom.igs.mha"),
        recording("BoneUltrasound_L14.igs.mha"),
    );
    let mut rows = Vec::new();
    for &seed in seeds {
        let mut cfg = Scenario::Random.config(Fidelity::Realistic, 2, seed);
        let (bg, which) = if seed % 2 == 0 {
            (&spine, "spine")
        } else {
            (&limb, "limb")
        };
        cfg.ultrasound.tissue = Some(bg.clone());
        rows.push(run(&format!("random {seed} on the {which}"), &cfg));
    }
    eprintln!("| member | recall | rotation median ° | in 95 % | without the scatter term | self-check ratio | lag open |");
    for r in &rows {
        eprintln!(
            "| {} | {:.4} | {:.3} | {:.3} | {:.3} | {:.2}{} | {} |",
            r.name,
            r.recall,
            r.rot_median,
            r.coverage,
            r.coverage_alone,
            r.scatter_ratio,
            if r.warned { " (warns)" } else { "" },
            if r.lag_open { "yes" } else { "no" }
        );
    }
    for r in &rows {
        assert!(r.recall >= 0.98, "{}: recall {}", r.name, r.recall);
        assert!(r.rot_median <= 0.25, "{}: {}°", r.name, r.rot_median);
        if r.lag_open {
            assert!(r.coverage >= 0.90, "{}: coverage {}", r.name, r.coverage);
        } else {
            assert!(
                (0.90..=0.99).contains(&r.coverage),
                "{}: coverage {}",
                r.name,
                r.coverage
            );
        }
        if r.coverage_alone < 0.8 {
            assert!(
                r.warned,
                "{}: {} without the scatter term and no warning (ratio {})",
                r.name, r.coverage_alone, r.scatter_ratio
            );
        }
    }
}

/// Issue #23's bar on real tissue: six members, seeds 141–146, not looked at before the
/// bars were written (131–132 were, while the detector learned tissue). 146 is a 4.4 MHz
/// echo clipped at 56 dB on the spine phantom's saturated near-field band: its plateau
/// has no trailing edge, and is taken one tail period long from its leading edge
/// (docs/detector.md, step 6). ~80 s on two cores.
#[test]
fn tissue_bars_on_six_members() {
    tissue_bars(&[141, 142, 143, 144, 145, 146]);
}

/// What is not real tissue is refused, naming the file: a tracker's recording (no
/// pixels), and `simulate --tissue` with it writes nothing.
#[test]
fn a_recording_without_tissue_is_refused() {
    let tracker = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/plus-temporal/WaterTankBottomTranslationTrackerBuffer.igs.mha");
    let e = read_tissue(&tracker).unwrap_err().to_string();
    assert!(
        e.contains("WaterTankBottomTranslationTrackerBuffer") && e.contains("no pixels"),
        "{e}"
    );
    let dir = common::scratch("tissue");
    let out = dir.join("out");
    let o = common::sonocal(&["simulate", common::p(&out), "--tissue", common::p(&tracker)]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("TrackerBuffer") && err.contains("no pixels"),
        "{err}"
    );
    assert!(!out.exists(), "nothing written");
    // The real one is read: cropped to its scanned area, its frames kept.
    let t = recording("BoneUltrasound_L14.igs.mha");
    assert_eq!(t.frames.len(), 6);
    assert!(t.frames[0].width >= 400 && t.frames[0].height >= 500);
}
