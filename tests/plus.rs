//! The PLUS recordings for real: `sonocal detect` against PLUS's own segmentation, and
//! `sonocal nwire` against PLUS's own calibration of the same two recordings (PLUS's
//! test accepts 1 mm / 0.5° from its baseline; the issue asks PRE3D within 8 % of
//! 1.247 ± 0.494 mm). Plus the N geometry on a synthetic phantom and bad input.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::path::Path;

use common::{json, ok, p, plus_data, scratch, sonocal};

use nalgebra::Vector3;
use sonocal::io::plus::Wire;

const CONFIG: &str = "PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml";
const RESULTS: &str = "FreehandCalibration3NWires.results.xml";
const CAL: &str = "fCal_Test_Calibration_3NWires.igs.mha";
const VAL: &str = "fCal_Test_Validation_3NWires.igs.mha";

/// `sonocal nwire` on `config`, PLUS's calibration recording and `validation`.
fn nwire(config: &Path, validation: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let cal = plus_data(CAL);
    let mut args = vec![
        "nwire",
        "--config",
        p(config),
        "--calibration",
        p(&cal),
        "--validation",
        p(validation),
        "--json",
        p(out),
    ];
    args.extend_from_slice(extra);
    sonocal(&args)
}

#[test]
fn detect_finds_plus_points_on_both_recordings() {
    let d = scratch("detect");
    for (rec, frames) in [(CAL, 188), (VAL, 94)] {
        let out = d.join(format!("{rec}.json"));
        let stdout = ok(&sonocal(&[
            "detect",
            p(&plus_data(rec)),
            "--json",
            p(&out),
            "--config",
            p(&plus_data(CONFIG)),
            "--reference",
            p(&plus_data(RESULTS)),
        ]));
        let v = json(&out);
        assert_eq!(v["frames"].as_array().unwrap().len(), frames);
        let a = &v["reference"]["agreement"];
        let found = a["found_fraction"].as_f64().unwrap();
        let extra = a["extra_fraction"].as_f64().unwrap();
        let median = a["median_offset_px"].as_f64().unwrap();
        assert!(found >= 0.98, "{rec}: {a}");
        assert!(extra <= 0.02, "{rec}: {a}");
        assert!(median < 0.5, "{rec}: {a}");
        assert_eq!(a["reference_points"].as_u64().unwrap(), 9 * frames as u64);
        assert!(stdout.contains("median offset"), "{stdout}");
        // Every frame names its nine wires in the phantom's order.
        let f0 = &v["frames"][0]["wires"];
        assert_eq!(f0.as_array().unwrap().len(), 9);
        assert_eq!(f0[0]["wire"], "1:E2_e2");
        assert_eq!(f0[8]["wire"], "9:K4_k4");
    }
}

#[test]
fn nwire_reproduces_plus_calibration() {
    let d = scratch("nwire");
    let out = d.join("nwire.json");
    let stdout = ok(&nwire(
        &plus_data(CONFIG),
        &plus_data(VAL),
        &out,
        &[
            "--baseline",
            p(&plus_data(RESULTS)),
            "--itk",
            p(&d.join("image_to_probe.tfm")),
        ],
    ));
    let v = json(&out);
    let itk = std::fs::read_to_string(d.join("image_to_probe.tfm")).unwrap();
    let back = sonocal::report::read_itk_transform(&itk).expect("ITK file");
    let m: Vec<f64> = v["image_to_probe"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(m.len(), 16);
    assert_eq!(&m[12..], &[0.0, 0.0, 0.0, 1.0]);
    let mm = nalgebra::Matrix4::from_row_slice(&m);
    assert!((back - mm).norm() < 1e-9 * mm.norm(), "{back} vs {mm}");
    let b = &v["baseline"];
    assert!(
        b["translation_difference_mm"].as_f64().unwrap() <= 1.0,
        "{b}"
    );
    assert!(b["rotation_difference_deg"].as_f64().unwrap() <= 0.5, "{b}");
    let pv = &v["pre3d_validation_mm"];
    let (mean, std) = (pv["mean"].as_f64().unwrap(), pv["std"].as_f64().unwrap());
    assert!(
        (mean - 1.247).abs() <= 0.08 * 1.247,
        "PRE3D validation {pv}"
    );
    assert!((std - 0.494).abs() <= 0.08 * 0.494, "PRE3D validation {pv}");
    let pc = &v["pre3d_calibration_mm"];
    assert!(
        (pc["mean"].as_f64().unwrap() - 1.155).abs() <= 0.08 * 1.155,
        "{pc}"
    );
    assert_eq!(v["frames"]["calibration"]["middle_wire_points"], 564);
    assert!(stdout.contains("PRE3D validation"), "{stdout}");

    // The result is a rig's geometry as it is: dataset.json may name it for image_to_probe,
    // as it may PLUS's own calibration result (an XML beside it).
    std::fs::copy(plus_data(RESULTS), d.join("plus_result.xml")).unwrap();
    let mut meta: serde_json::Value = serde_json::from_str(&sonocal::io::dataset::meta_json(
        &sonocal::DatasetMeta::paper_default(),
    ))
    .unwrap();
    let img = meta["image"].as_object_mut().unwrap();
    for k in ["mm_per_px", "origin_px", "probe_thickness_mm"] {
        img.remove(k);
    }
    img.insert("width".into(), 820.into());
    img.insert("height".into(), 616.into());
    for (name, want) in [
        ("nwire.json", mm),
        (
            "plus_result.xml",
            sonocal::io::plus::read_results(&plus_data(RESULTS))
                .unwrap()
                .image_to_probe,
        ),
    ] {
        meta["image_to_probe"] = name.into();
        let file = d.join("dataset.json");
        std::fs::write(&file, meta.to_string()).unwrap();
        let (got, warnings) =
            sonocal::io::dataset::parse_meta_warned(&file, &meta.to_string()).expect(name);
        assert!(warnings.is_empty(), "{warnings:?}");
        assert_eq!(
            got.image.map,
            sonocal::geometry::ImageMap::Matrix(want),
            "{name}"
        );
        // PLUS's pixels are not square: 0.078 × 0.074 mm.
        assert!(
            (got.image.mm_per_px[0] - 0.0782).abs() < 5e-4,
            "{:?}",
            got.image.mm_per_px
        );
        assert!(
            (got.image.mm_per_px[1] - 0.0736).abs() < 5e-4,
            "{:?}",
            got.image.mm_per_px
        );
    }
    meta["image_to_probe"] = "../nwire.json".into();
    let e = sonocal::io::dataset::parse_meta(&d.join("dataset.json"), &meta.to_string())
        .expect_err("outside")
        .to_string();
    assert!(e.contains("inside it"), "{e}");
}

/// A frame marked INVALID is skipped and counted, not used; the calibration goes on.
#[test]
fn invalid_frames_are_skipped_and_counted() {
    let d = scratch("invalid");
    let src = std::fs::read(plus_data(VAL)).unwrap();
    let end = src
        .windows(24)
        .position(|w| w == b"ElementDataFile = LOCAL\n")
        .unwrap();
    let header = std::str::from_utf8(&src[..end])
        .unwrap()
        .replace(
            "Seq_Frame0005_ImageStatus = OK",
            "Seq_Frame0005_ImageStatus = INVALID",
        )
        .replace(
            "Seq_Frame0007_ProbeToTrackerTransformStatus = OK",
            "Seq_Frame0007_ProbeToTrackerTransformStatus = INVALID",
        );
    let mut bytes = header.into_bytes();
    bytes.extend_from_slice(&src[end..]);
    let val = d.join("val.igs.mha");
    std::fs::write(&val, bytes).unwrap();
    let out = d.join("nwire.json");
    ok(&nwire(&plus_data(CONFIG), &val, &out, &[]));
    let v = json(&out);
    assert_eq!(
        v["frames"]["validation"]["invalid"],
        serde_json::json!([5, 7])
    );
    assert_eq!(v["frames"]["validation"]["middle_wire_points"], 3 * 92);
    let det = d.join("det.json");
    let stdout = ok(&sonocal(&["detect", p(&val), "--json", p(&det)]));
    assert!(stdout.contains("1 invalid (skipped)"), "{stdout}");
    assert_eq!(json(&det)["invalid_frames"], serde_json::json!([5]));
}

#[test]
fn bad_configuration_and_inputs_are_clear_errors() {
    let d = scratch("bad");
    let cfg = std::fs::read_to_string(plus_data(CONFIG)).unwrap();
    let cases = [
        (
            "noref.xml",
            cfg.replace("From=\"Phantom\" To=\"Reference\"", "From=\"Phantom\" To=\"Elsewhere\""),
            "Phantom",
        ),
        (
            "twowires.xml",
            cfg.replace(
                "<Wire Name=\"3:J2_j2\" EndPointFront=\"45.0 0.0 10.0\" EndPointBack=\"45.0 40.0 10.0\" />",
                "",
            ),
            "2 wires, 3 expected",
        ),
        (
            "notparallel.xml",
            cfg.replace("EndPointBack=\"45.0 40.0 10.0\"", "EndPointBack=\"55.0 40.0 10.0\""),
            "not parallel",
        ),
        ("broken.xml", cfg[..cfg.len() / 2].to_string(), "not XML"),
        // Issue #11: the configuration is not trusted. A radius of metres burned 55 s
        // before "too few middle-wire points"; negative radius and threshold, a wire of
        // no length and a singular Phantom → Reference were taken and changed the answer.
        (
            "radius1000.xml",
            cfg.replace(
                "MorphologicalOpeningCircleRadiusMm=\"0.27\"",
                "MorphologicalOpeningCircleRadiusMm=\"1000\"",
            ),
            "MorphologicalOpeningCircleRadiusMm = 1000: must be within [0, 10]",
        ),
        (
            "radius9.xml",
            cfg.replace(
                "MorphologicalOpeningCircleRadiusMm=\"0.27\"",
                "MorphologicalOpeningCircleRadiusMm=\"9\"",
            ),
            "at most 32 px",
        ),
        (
            "radiusneg.xml",
            cfg.replace(
                "MorphologicalOpeningCircleRadiusMm=\"0.27\"",
                "MorphologicalOpeningCircleRadiusMm=\"-1\"",
            ),
            "MorphologicalOpeningCircleRadiusMm = -1",
        ),
        (
            "thresholdneg.xml",
            cfg.replace("ThresholdImagePercent=\"10\"", "ThresholdImagePercent=\"-5\""),
            "ThresholdImagePercent = -5",
        ),
        (
            "zerowire.xml",
            cfg.replace(
                "EndPointFront=\"45.0 0.0 10.0\" EndPointBack=\"45.0 40.0 10.0\"",
                "EndPointFront=\"45.0 0.0 10.0\" EndPointBack=\"45.0 0.0 10.0\"",
            ),
            "3:J2_j2\": its ends are 0.0000 mm apart",
        ),
        (
            "singular.xml",
            cfg.replace(
                "-0.999657 -0.024738 -0.00864693 87.8909",
                "0 0 0 87.8909",
            ),
            "Phantom\" To=\"Reference\": is not rigid",
        ),
    ];
    for (name, text, want) in cases {
        let path = d.join(name);
        assert_ne!(
            text, cfg,
            "{name}: the replacement found nothing to replace"
        );
        std::fs::write(&path, text).unwrap();
        let t = std::time::Instant::now();
        let o = nwire(&path, &plus_data(VAL), &d.join("out.json"), &[]);
        assert!(
            t.elapsed().as_secs() < 20,
            "{name}: refused only after work"
        );
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{name}: {err}");
        assert!(err.contains(want), "{name}: {err}");
        assert!(!d.join("out.json").exists(), "{name}: nothing written");
    }
    // A results file for other recordings: no section starts at the input's first frame.
    let o = sonocal(&[
        "detect",
        p(&plus_data(VAL)),
        "--json",
        p(&d.join("det.json")),
        "--reference",
        p(&plus_data(CONFIG)),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(!d.join("det.json").exists());
}

fn wire(name: &str, f: [f64; 3], b: [f64; 3]) -> Wire {
    Wire {
        name: name.into(),
        front: Vector3::from(f),
        back: Vector3::from(b),
    }
}

/// On a synthetic N cut by a line in its plane, the middle point from the image ratio is
/// the true crossing, whatever the line's slant (an image is a similarity of the plane).
#[test]
fn middle_point_is_the_true_crossing() {
    let n = [
        wire("1", [20.0, 0.0, 10.0], [20.0, 40.0, 10.0]),
        wire("2", [40.0, 0.0, 10.0], [25.0, 40.0, 10.0]),
        wire("3", [45.0, 0.0, 10.0], [45.0, 40.0, 10.0]),
    ];
    for (ya, yc) in [(10.0, 10.0), (5.0, 30.0), (33.0, 2.0)] {
        let a = Vector3::new(20.0, ya, 10.0);
        let c = Vector3::new(45.0, yc, 10.0);
        // The crossing of line a→c with wire 2 (2-D line intersection in z = 10).
        let (p, r) = (n[1].front, n[1].back - n[1].front);
        let q = c - a;
        let den = q.x * r.y - q.y * r.x;
        let t = ((p.x - a.x) * r.y - (p.y - a.y) * r.x) / den;
        let truth = a + q * t;
        // Image: a rotation by 30°, a scale of 12.8 px/mm and a shift.
        let img = |v: Vector3<f64>| {
            let (s, co) = (30f64.to_radians().sin(), 30f64.to_radians().cos());
            [
                100.0 + 12.8 * (co * v.x - s * v.y),
                50.0 + 12.8 * (s * v.x + co * v.y),
            ]
        };
        let got = sonocal::nwire::middle_point(&n, img(a), img(truth), img(c)).unwrap();
        assert!((got - truth).norm() < 1e-9, "{got} vs {truth}");
    }
}

/// A file of PLUS's temporal-calibration recording in tests/data/plus-temporal.
fn temporal_data(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/plus-temporal")
        .join(name)
}

const TANK_VIDEO: &str = "WaterTankBottomTranslationVideoBuffer.igs.mha";
const TANK_TRACKER: &str = "WaterTankBottomTranslationTrackerBuffer.igs.mha";

/// PLUS's own result on its recording: `TrackerLagSec` of its baseline file.
fn plus_tracker_lag_s() -> f64 {
    let text =
        std::fs::read_to_string(temporal_data("TemporalCalibrationResultsBaseline.xml")).unwrap();
    let v = text.split("TrackerLagSec=\"").nth(1).unwrap();
    v[..v.find('"').unwrap()].parse().unwrap()
}

/// `sonocal temporal` on PLUS's water-tank recording (video and tracker files, the
/// probe's ProbeToReference composed from ProbeToTracker and ReferenceToTracker as PLUS's
/// test asks): PLUS's TrackerLagSec within PLUS's own test tolerance (5 ms), both
/// conventions in the result, its interval around it, the half-period alias not taken,
/// and the figure written.
#[test]
fn temporal_calibration_reproduces_plus_on_its_recording() {
    let d = scratch("temporal-plus");
    let (json_out, fig) = (d.join("t.json"), d.join("t.png"));
    ok(&sonocal(&[
        "temporal",
        p(&temporal_data(TANK_VIDEO)),
        "--tracker",
        p(&temporal_data(TANK_TRACKER)),
        "--probe-transform",
        "ProbeToReference",
        "--json",
        p(&json_out),
        "--figure",
        p(&fig),
    ]));
    let r = json(&json_out);
    let plus = plus_tracker_lag_s();
    assert!((plus + 0.0648).abs() < 1e-3, "baseline read as {plus}");
    let ours = r["plus_tracker_lag_s"].as_f64().unwrap();
    assert!((ours - plus).abs() <= 0.005, "{ours} vs PLUS's {plus}");
    assert_eq!(r["lag_s"].as_f64().unwrap(), -ours);
    let lo = r["interval_s"][0].as_f64().unwrap();
    let hi = r["interval_s"][1].as_f64().unwrap();
    assert!(lo < -ours && -ours < hi && hi - lo < 0.05, "{lo} {hi}");
    assert_eq!(r["video"]["frames"], 201);
    assert_eq!(r["tracker"]["transform"], "ProbeToReference");
    assert!(r["agreement"]["correlation"].as_f64().unwrap().abs() > 0.95);
    let warnings = r["warnings"].to_string();
    assert!(!warnings.contains("ambiguous"), "{warnings}");
    for v in r["valleys"].as_array().unwrap().iter().skip(1) {
        assert!(v["periods_preferring"].as_u64().unwrap() <= 2, "{v}");
    }
    let png = std::fs::read(&fig).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    // docs/temporal.md names every key of the result and of its blocks.
    let doc =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/temporal.md"))
            .unwrap();
    let mut keys: Vec<String> = r.as_object().unwrap().keys().cloned().collect();
    for block in ["agreement", "video", "tracker", "search", "signals"] {
        keys.extend(r[block].as_object().unwrap().keys().cloned());
    }
    for k in keys {
        assert!(
            doc.contains(&format!("`{k}`")),
            "docs/temporal.md does not name `{k}`"
        );
    }
}

/// The tracker's clock moved by Δ moves the lag by Δ (within 1 ms): the answer follows
/// the recording, not the search's grid or its start.
#[test]
fn temporal_lag_follows_a_moved_tracker_clock() {
    use sonocal::temporal;
    let video = temporal::read_video(&temporal_data(TANK_VIDEO), None).unwrap();
    let tracker = temporal::read_tracker(&temporal_data(TANK_TRACKER), None).unwrap();
    let opts = temporal::Options::default();
    let base = temporal::align(&video, &tracker, &opts).unwrap().lag_s;
    for dt in [-0.1, -0.03, 0.03, 0.1] {
        let moved = temporal::align(&video, &tracker.shifted(dt), &opts).unwrap();
        // A tracker stamped Δ later: a frame's pose is Δ later on it, the lag Δ less.
        let moved_by = base - moved.lag_s;
        assert!((moved_by - dt).abs() <= 0.001, "Δ {dt}: moved {moved_by}");
    }
}

/// Each lag recovered from one simulated tank recording, restamped: within 1 ms, inside
/// its interval, every frame's line the bottom's.
fn tank_lags(cfg: &sonocal::sim::tank::TankConfig, lags: &[f64]) {
    use sonocal::temporal;
    let rec = sonocal::sim::tank::simulate_tank(cfg);
    let (w, h) = (rec.config.width, rec.config.height);
    let frames = rec
        .frames
        .iter()
        .enumerate()
        .map(|(i, (t, img))| Ok((i, *t, img.clone())));
    let lines = temporal::frame_lines(frames, temporal::Clip::whole(w, h)).unwrap();
    let tracker = temporal::TrackerTrack {
        path: "tracker".into(),
        transform: "ProbeToReference".into(),
        made_from: String::new(),
        timestamps_s: rec.tracker.iter().map(|s| s.0).collect(),
        positions_mm: rec
            .tracker
            .iter()
            .map(|(_, p, r)| {
                let m = r.try_inverse().unwrap() * p;
                [m[(0, 3)], m[(1, 3)], m[(2, 3)]]
            })
            .collect(),
        samples_total: rec.tracker.len(),
        samples_invalid: 0,
    };
    for &lag in lags {
        let mut video = temporal::VideoLines {
            path: "video".into(),
            clip: temporal::Clip::whole(w, h),
            frames: lines.clone(),
            frames_total: lines.len(),
            frames_invalid: 0,
        };
        // The frames' timestamps `lag` later than their truth.
        for f in &mut video.frames {
            f.timestamp_s += lag - cfg.lag_s;
        }
        let a = temporal::align(&video, &tracker, &temporal::Options::default()).unwrap();
        assert!((a.lag_s - lag).abs() <= 0.001, "lag {lag}: {}", a.lag_s);
        let [lo, hi] = a.interval_s.unwrap();
        assert!(lo <= lag && lag <= hi, "lag {lag}: {lo}…{hi}");
        assert_eq!(a.frames_off_line + a.frames_without_line, 0, "lag {lag}");
        // The bottom's line: the motion's scale is the pixel's (a multiple's is half).
        assert!(
            (a.mm_per_row - cfg.mm_per_px).abs() < 0.003,
            "{}",
            a.mm_per_row
        );
    }
}

/// The simulated water tank (its own rendering: specular bottom, reverberation, ringdown,
/// a fixed line-like artefact, speckle; a hand's irregular motion): every lag from −300
/// to +300 ms recovered within 1 ms, inside its interval, the artefact never taken.
#[test]
fn temporal_recovers_simulated_tank_lags() {
    let cfg = sonocal::sim::tank::TankConfig::default();
    tank_lags(&cfg, &[-0.3, -0.2, -0.1, -0.04, 0.0, 0.065, 0.15, 0.3]);
}

/// A reverberation as bright as the bottom itself (a line-like echo at twice the depth,
/// moving twice as far) is not taken for the bottom.
#[test]
fn temporal_is_not_misled_by_a_bright_reverberation() {
    let cfg = sonocal::sim::tank::TankConfig {
        reverberation: 1.0,
        seed: 2,
        ..Default::default()
    };
    tank_lags(&cfg, &[-0.12, 0.09]);
}

/// `simulate --scenario water-tank --lag` writes PLUS's two files and the truth;
/// `temporal` on them gives the lag the truth says, in both conventions.
#[test]
fn temporal_on_a_simulated_tank_from_the_command_line() {
    let d = scratch("temporal-sim");
    let tank = d.join("tank");
    let out = ok(&sonocal(&[
        "simulate",
        p(&tank),
        "--scenario",
        "water-tank",
        "--lag",
        "-150ms",
        "--seed",
        "3",
    ]));
    assert!(out.contains("water tank"), "{out}");
    let truth = json(&tank.join("truth.json"));
    assert_eq!(truth["lag_s"].as_f64().unwrap(), -0.15);
    let r = d.join("r.json");
    ok(&sonocal(&[
        "temporal",
        p(&tank.join("video.igs.mha")),
        "--tracker",
        p(&tank.join("tracker.igs.mha")),
        "--json",
        p(&r),
    ]));
    let r = json(&r);
    assert!(
        (r["lag_s"].as_f64().unwrap() + 0.15).abs() <= 0.001,
        "{}",
        r["lag_s"]
    );
    assert!((r["plus_tracker_lag_s"].as_f64().unwrap() - 0.15).abs() <= 0.001);
    assert_eq!(
        r["tracker"]["made_from"],
        "ReferenceToTrackerTransform⁻¹ · ProbeToTrackerTransform"
    );
    // Options of the breast phantom do not apply to a tank.
    let o = sonocal(&[
        "simulate",
        p(&d.join("x")),
        "--scenario",
        "water-tank",
        "--sweep",
        "3",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--sweep does not apply"));
    assert!(!d.join("x").exists());
}

/// Bad input to `temporal` is refused with the file and what is wrong, nothing written.
#[test]
fn temporal_refuses_bad_input_by_name() {
    let d = scratch("temporal-bad");
    let out = d.join("r.json");
    let video = temporal_data(TANK_VIDEO);
    let tracker = temporal_data(TANK_TRACKER);
    let cases: Vec<(Vec<&str>, i32, &str)> = vec![
        // The tracker's file given as the video.
        (vec![p(&tracker)], 1, "holds no pixels"),
        // A transform the frames cannot make.
        (
            vec![
                p(&video),
                "--tracker",
                p(&tracker),
                "--probe-transform",
                "NeedleToReference",
            ],
            1,
            "no NeedleToReferenceTransform",
        ),
        // A video alone that carries no transforms.
        (vec![p(&video)], 1, "the frames carry no transforms"),
        // A clip outside the frames.
        (
            vec![
                p(&video),
                "--tracker",
                p(&tracker),
                "--clip",
                "700,0,200,100",
            ],
            1,
            "is not inside the 820×616 frames",
        ),
        (
            vec![p(&video), "--tracker", p(&tracker), "--clip", "1,2,3"],
            2,
            "X,Y,WIDTH,HEIGHT",
        ),
        (
            vec![p(&video), "--tracker", p(&tracker), "--max-lag", "9s"],
            2,
            "outside",
        ),
    ];
    for (args, code, says) in cases {
        let mut a = vec!["temporal"];
        a.extend(args.iter());
        a.extend(["--json", p(&out)]);
        let o = sonocal(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(code), "{a:?}: {err}");
        assert!(err.contains(says), "{a:?}: {err}");
        assert!(!out.exists(), "{a:?} wrote its output");
    }
}
