//! `sonocal convert` between a dataset folder and a sequence file, both ways, and
//! `calibrate` on a sequence file: the same calibration from all three; a PLUS recording
//! read as a dataset with a given geometry; bad conversions refused.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::path::Path;

use common::{json, ok, p, scratch, sonocal};

fn phases(path: &Path) -> Vec<serde_json::Value> {
    json(path)["phases"].as_array().unwrap().clone()
}

#[test]
fn folder_to_sequence_and_back_calibrates_the_same() {
    let d = scratch("roundtrip");
    let ds = d.join("ds");
    ok(&sonocal(&[
        "simulate",
        p(&ds),
        "--cycles",
        "2",
        "--seed",
        "11",
    ]));
    let seq = d.join("ds.igs.mha");
    let out = ok(&sonocal(&["convert", p(&ds), p(&seq)]));
    assert!(out.contains("360 frames"), "{out}");
    let back = d.join("back");
    let out = ok(&sonocal(&["convert", p(&seq), p(&back)]));
    assert!(
        out.contains("180 in sequence 1, 180 in sequence 2"),
        "{out}"
    );
    // The header keeps the geometry and truth; the frames' pixels are unchanged.
    let h = sonocal::io::mha::read_header(&seq).unwrap();
    assert!(h.get("SonocalDataset").is_some() && h.get("SonocalTruth").is_some());
    let a = sonocal::io::dataset::read_dataset(&ds).unwrap();
    let b = sonocal::io::dataset::read_dataset(&back).unwrap();
    assert_eq!(a.meta, b.meta);
    assert_eq!(a.truth, b.truth);
    assert_eq!(a.frames.len(), b.frames.len());
    for (fa, fb) in a.frames.iter().zip(&b.frames) {
        assert_eq!(
            (fa.sequence, fa.frame, fa.timestamp_s),
            (fb.sequence, fb.frame, fb.timestamp_s)
        );
        let (ia, ib) = (
            sonocal::io::dataset::load_frame(&a, fa).unwrap(),
            sonocal::io::dataset::load_frame(&b, fb).unwrap(),
        );
        assert_eq!(ia, ib, "sequence {} frame {}", fa.sequence, fa.frame);
        // The pose at the frame is the one the folder's tracker samples interpolate to.
        let (pa, pb) = (
            a.pose_at(fa.sequence, fa.timestamp_s).unwrap(),
            b.pose_at(fb.sequence, fb.timestamp_s).unwrap(),
        );
        assert!(pa.rotation.angle_to(&pb.rotation) < 1e-12);
        assert!((pa.translation - pb.translation).norm() < 1e-9);
    }
    // acquire publishes a sequence file as it does a folder.
    let service = format!("sonocal-convert-{}", std::process::id());
    let o = sonocal(&[
        "acquire",
        p(&seq),
        "--frames",
        "--rate",
        "max",
        "--service",
        &service,
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && err.contains("360 samples"), "{err}");
    // calibrate on the folder, on the sequence file and on the folder written back. A
    // sequence file holds one pose per frame (at its time), not the tracker's samples, so
    // the shared-parameter estimation sees another tracker stream: the files are compared
    // without it.
    let mut results = Vec::new();
    for (name, input) in [("a", &ds), ("b", &seq), ("c", &back)] {
        let json = d.join(format!("{name}.json"));
        ok(&sonocal(&[
            "calibrate",
            p(input),
            "--estimate",
            "none",
            "--backend",
            "cpu",
            "--json",
            p(&json),
        ]));
        results.push(phases(&json));
    }
    for r in &results[1..] {
        assert_eq!(r.len(), results[0].len());
        for (x, y) in results[0].iter().zip(r) {
            assert_eq!(x["frames"], y["frames"]);
            let (tx, ty) = (
                x["theta_rad"].as_f64().unwrap(),
                y["theta_rad"].as_f64().unwrap(),
            );
            // The swarm runs in f32 and stops at a tolerance: the last bits of the pose
            // (renormalised quaternions) move θ by ~1e-9 rad at most.
            assert!((tx - ty).abs() < 1e-7, "phase {}: {tx} vs {ty}", x["phase"]);
        }
    }
}

/// A PLUS recording holds one curve: given alone it is refused with what to do; named in
/// dataset.json's `recordings` (one curve a tracked sequence file, the other PLUS's separate
/// video and tracker files) it is read in place, every tracker sample kept, each frame's pose
/// PLUS's `ProbeToTrackerTransform`, and `convert` writes it out as tables.
#[test]
fn plus_recordings_read_in_place() {
    let d = scratch("plus");
    let rec = common::plus_data("fCal_Test_Validation_3NWires.igs.mha");
    let temporal = |f: &str| {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data/plus-temporal")
            .join(f)
    };
    let mut meta = sonocal::DatasetMeta::paper_default();
    meta.image.width = 820;
    meta.image.height = 616;
    let mp = d.join("dataset.json");
    std::fs::write(&mp, sonocal::io::dataset::meta_json(&meta)).unwrap();
    // Without a geometry: refused, saying what is missing.
    let o = sonocal(&["convert", p(&rec), p(&d.join("nometa"))]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--meta") && err.contains("fCal_Test_Validation"),
        "{err}"
    );
    // With one, still refused: which curve it is, nothing says.
    for args in [
        vec!["convert", p(&rec), p(&d.join("one")), "--meta", p(&mp)],
        vec!["calibrate", p(&rec), "--meta", p(&mp)],
    ] {
        let o = sonocal(&args);
        assert_eq!(o.status.code(), Some(1), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("holds one curve") && err.contains("\"recordings\""),
            "{err}"
        );
    }
    assert!(
        !d.join("nometa").exists() && !d.join("one").exists(),
        "nothing written"
    );
    // In place: the folder's dataset.json names both curves' recordings.
    let folder = d.join("rig");
    std::fs::create_dir(&folder).unwrap();
    std::fs::copy(&rec, folder.join("c1.igs.mha")).unwrap();
    for f in [
        "WaterTankBottomTranslationVideoBuffer.igs.mha",
        "WaterTankBottomTranslationTrackerBuffer.igs.mha",
    ] {
        std::fs::copy(temporal(f), folder.join(f)).unwrap();
    }
    let mut v: serde_json::Value =
        serde_json::from_str(&sonocal::io::dataset::meta_json(&meta)).unwrap();
    v["recordings"] = serde_json::json!({
        "1": "c1.igs.mha",
        "2": {"video": "WaterTankBottomTranslationVideoBuffer.igs.mha",
              "tracker": "WaterTankBottomTranslationTrackerBuffer.igs.mha"}});
    std::fs::write(folder.join("dataset.json"), v.to_string()).unwrap();
    let ds = sonocal::io::dataset::read_dataset(&folder).unwrap();
    assert_eq!(ds.frames.iter().filter(|f| f.sequence == 1).count(), 94);
    // The tracker's 5000 samples span 125 s; the video's 201 frames its last 17 s.
    assert_eq!(ds.poses[1].len(), 5000);
    assert_eq!(ds.frames.iter().filter(|f| f.sequence == 2).count(), 201);
    // Curve 1's poses are PLUS's ProbeToTrackerTransform of each frame.
    let h = sonocal::io::mha::read_header(&rec).unwrap();
    let m = h.frame_info[0]
        .transform("ProbeToTracker")
        .unwrap()
        .to_matrix();
    let pm = ds.poses[0][0].pose.matrix();
    assert!((pm - m).norm() < 1e-4, "{pm} vs {m}");
    // A frame read in place is the file's frame, whichever order frames are asked for.
    let mut reader = sonocal::io::mha::SequenceReader::open(&rec).unwrap();
    let first = reader.next_frame().unwrap().unwrap().image;
    let tenth = reader.frame_at(10).unwrap().image;
    let f10 = ds
        .frames
        .iter()
        .find(|f| f.sequence == 1 && f.frame == 10)
        .unwrap();
    let f0 = ds
        .frames
        .iter()
        .find(|f| f.sequence == 1 && f.frame == 0)
        .unwrap();
    assert_eq!(
        sonocal::io::dataset::load_frame(&ds, f10).unwrap().data,
        tenth.data
    );
    assert_eq!(
        sonocal::io::dataset::load_frame(&ds, f0).unwrap().data,
        first.data
    );
    // Out as tables: every tracker sample kept.
    let out = d.join("tables");
    let text = ok(&sonocal(&["convert", p(&folder), p(&out)]));
    assert!(
        text.contains("295 frames") && text.contains("5094 tracker samples"),
        "{text}"
    );
    let back = sonocal::io::dataset::read_dataset(&out).unwrap();
    assert_eq!(back.poses[1].len(), 5000);
    assert_eq!(back.poses[0].len(), ds.poses[0].len());
    for (a, b) in back.poses[0].iter().zip(&ds.poses[0]) {
        assert_eq!(a.timestamp_s, b.timestamp_s);
        assert!((a.pose.matrix() - b.pose.matrix()).norm() < 1e-9);
    }
    assert!(back.meta.recordings.is_none());
    // A geometry of another size is refused, naming both sizes.
    v["image"]["width"] = 640.into();
    v["image"]["height"] = 480.into();
    std::fs::write(folder.join("dataset.json"), v.to_string()).unwrap();
    let err = sonocal::io::dataset::read_dataset(&folder)
        .unwrap_err()
        .to_string();
    assert!(err.contains("820×616") && err.contains("640×480"), "{err}");
    // Tables beside recordings: which is meant is not guessed.
    std::fs::write(folder.join("frames.csv"), "x").unwrap();
    let err = sonocal::io::dataset::read_dataset(&folder)
        .unwrap_err()
        .to_string();
    assert!(err.contains("remove one"), "{err}");
    // Two folders without recordings, or two sequence files: not a conversion.
    for (a, b) in [
        (d.join("x"), d.join("y")),
        (d.join("x.mha"), d.join("y.mha")),
    ] {
        let o = sonocal(&["convert", p(&a), p(&b)]);
        assert_eq!(o.status.code(), Some(1));
    }
}

/// `calibrate --export DIR`: an ITK transform file per phase and curve holding that
/// phase's image → breast (as the result JSON gives it), and the three figures.
#[test]
fn calibrate_exports_itk_transforms_and_figures() {
    let d = scratch("export");
    let ds = d.join("ds");
    common::simulated_with(&ds, &["--seed", "5"]);
    let json = d.join("r.json");
    let ex = d.join("export");
    ok(&sonocal(&[
        "calibrate",
        p(&ds),
        "--backend",
        "cpu",
        "--json",
        p(&json),
        "--export",
        p(&ex),
    ]));
    let ph = phases(&json);
    assert_eq!(ph.len(), 90);
    let mut n = 0;
    for x in &ph {
        for s in ["1", "2"] {
            let want: Vec<f64> = x["image_to_breast"][s]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let name = format!(
                "cycle{}_phase{:02}_curve{s}.tfm",
                x["cycle"],
                x["phase"].as_u64().unwrap()
            );
            let text = std::fs::read_to_string(ex.join(&name)).unwrap();
            assert!(text.starts_with("#Insight Transform File V1.0\n#Transform 0\nTransform: AffineTransform_double_3_3\n"));
            let m = sonocal::report::read_itk_transform(&text).expect("parses");
            let want = nalgebra::Matrix4::from_row_slice(&want);
            assert!(
                (m - want).norm() < 1e-9 * want.norm(),
                "{name}: {m} vs {want}"
            );
            n += 1;
        }
    }
    assert_eq!(n, 180);
    for f in [
        "theta.png",
        "marker_errors.png",
        "detections_seq1_frame0.png",
    ] {
        let bytes = std::fs::read(ex.join(f)).unwrap();
        assert!(
            bytes.starts_with(b"\x89PNG\r\n\x1a\n") && bytes.len() > 2000,
            "{f}"
        );
    }
}

#[test]
fn compare_prints_measured_rows_beside_the_quoted() {
    let d = scratch("compare");
    let json = d.join("cmp.json");
    let out = ok(&sonocal(&["compare", "--json", p(&json)]));
    assert!(out.contains("Table 4, measured"), "{out}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = v["rows"].as_array().unwrap();
    let find = |m: &str, k: &str| {
        rows.iter()
            .find(|r| r["method"].as_str().unwrap().contains(m) && r["metric"] == k)
            .unwrap_or_else(|| panic!("{m} {k} missing: {v}"))
    };
    for k in [
        "CR, leave-one-phase-out",
        "TRE, leave-one-phase-out",
        "CR, cross-cycle",
        "TRE, cross-cycle",
    ] {
        let r = find("this engine (markers", k);
        assert!(r["value_mm"].as_f64().unwrap() > 0.0);
        assert!(r["source"].as_str().unwrap().starts_with("measured"));
    }
    let pre = find("N-wire, this engine", "PRE3D, validation");
    assert!(
        (pre["value_mm"].as_f64().unwrap() - 1.247).abs() < 0.1,
        "{pre}"
    );
    assert!(pre["source"].as_str().unwrap().contains("PLUS recordings"));
    assert_eq!(find("Carbajal", "CR")["value_mm"], 1.97);
    assert!(find("Carbajal", "CR")["source"]
        .as_str()
        .unwrap()
        .starts_with("quoted"));
}

/// A sequence file's pose obeys the same rule as a poses.csv row (issue #11: a zero
/// quaternion calibrated with exit 0, a norm of 1.5 was normalised silently).
#[test]
fn sequence_file_poses_are_checked_as_csv_poses_are() {
    let d = scratch("quat");
    let ds = d.join("ds");
    common::simulated(&ds);
    let seq = d.join("ds.mha");
    ok(&sonocal(&["convert", p(&ds), p(&seq), "--uncompressed"]));
    let bytes = std::fs::read(&seq).unwrap();
    let key = b"Seq_Frame0000_SonocalProbeToTrackerPose = ";
    let i = bytes
        .windows(key.len())
        .position(|w| w == key)
        .expect("pose field");
    let j = i + bytes[i..].iter().position(|&b| b == b'\n').unwrap();
    for (name, value, needle) in [
        ("zero", "0 0 0 0 1 2 3", "norm 0.0000"),
        ("long", "1.5 0 0 0 1 2 3", "norm 1.5000"),
    ] {
        let bad = d.join(format!("{name}.mha"));
        let mut b = bytes[..i + key.len()].to_vec();
        b.extend_from_slice(value.as_bytes());
        b.extend_from_slice(&bytes[j..]);
        std::fs::write(&bad, b).unwrap();
        let o = sonocal(&["calibrate", p(&bad)]);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{stderr}");
        assert!(
            stderr.contains("frame 0") && stderr.contains(needle),
            "{stderr}"
        );
    }
}

/// What sonocal writes it reads back: a long simulation's truth (30 cycles: over 1 MiB
/// of JSON, past a header line's limit) is written over several header lines and read
/// back whole.
#[test]
fn a_long_truth_is_written_so_that_it_reads_back() {
    use sonocal::sim::{Fidelity, SimConfig};
    let d = scratch("long-truth");
    let mut cfg = SimConfig::new(Fidelity::Ideal, 30, 5);
    // Small frames: the truth's size is per frame, not per pixel.
    cfg.meta.image.width = 96;
    cfg.meta.image.height = 64;
    let ds = sonocal::sim::simulate(&cfg, &|| {});
    let truth = serde_json::to_string(ds.truth.as_ref().expect("truth")).expect("json");
    assert!(
        truth.len() > sonocal::io::mha::MAX_LINE_BYTES,
        "{}",
        truth.len()
    );
    let seq = d.join("long.igs.mha");
    sonocal::io::convert::write_sequence(&ds, &seq, true, &|| {}).expect("written");
    let back = sonocal::io::convert::read_sequence_dataset(&seq, None).expect("read back");
    // As read through serde_json (which parses floats to within an ulp) the same truth.
    let reparsed: sonocal::recording::Truth = serde_json::from_str(&truth).expect("parse");
    let same = serde_json::to_string(back.truth.as_ref().expect("truth back")).expect("json")
        == serde_json::to_string(&reparsed).expect("json");
    assert!(same, "the truth read back differs");
    assert_eq!(back.frames.len(), ds.frames.len());
}

/// The same simulated recording written as a lab's PLUS folder (each curve a video and a
/// tracker file, no sonocal field) and as tables calibrates to the same phases: within
/// 1e-8 rad (the tracker's poses go through a matrix one way, a quaternion the other).
#[test]
fn a_plus_folder_calibrates_as_its_tables() {
    use sonocal::calibrate::{calibrate, CalibrationConfig};
    let d = scratch("as-plus");
    let ds = sonocal::sim::simulate(
        &sonocal::sim::SimConfig::new(sonocal::sim::Fidelity::Realistic, 2, 3),
        &|| {},
    );
    let (plus, tables) = (d.join("plus"), d.join("tables"));
    sonocal::io::recordings::write_plus_dataset(&plus, false, &ds, true).expect("plus");
    sonocal::io::dataset::write_dataset(&tables, false, &ds, &|| {}).expect("tables");
    // Nothing of sonocal's in the recordings: what PLUS would have written.
    let h = sonocal::io::mha::read_header(&plus.join("c1_video.igs.mha")).expect("header");
    assert!(h
        .frame_info
        .iter()
        .all(|f| f.fields.keys().all(|k| !k.starts_with("Sonocal"))));
    assert!(h.global.iter().all(|(k, _)| !k.starts_with("Sonocal")));
    let (a, b) = (
        sonocal::io::dataset::read_dataset(&plus).expect("read plus"),
        sonocal::io::dataset::read_dataset(&tables).expect("read tables"),
    );
    assert_eq!(a.frames.len(), b.frames.len());
    assert_eq!(a.poses[0].len(), b.poses[0].len());
    let cfg = CalibrationConfig::default();
    let (ca, cb) = (
        calibrate(&a, &cfg, &Default::default()).expect("plus"),
        calibrate(&b, &cfg, &Default::default()).expect("tables"),
    );
    assert_eq!(ca.phases.len(), 180);
    for (p, q) in ca.phases.iter().zip(&cb.phases) {
        let (x, y) = (
            p.solution.as_ref().expect("a"),
            q.solution.as_ref().expect("b"),
        );
        let d = x
            .params
            .iter()
            .zip(&y.params)
            .map(|(u, v)| (u - v).abs())
            .fold(0.0, f64::max);
        assert!(d < 1e-8, "cycle {} phase {}: {d}", p.cycle, p.phase);
    }
    assert_eq!(
        ca.verdict.status,
        sonocal::calibrate::verdict::Status::Ok,
        "{:?}",
        ca.verdict
    );
}
