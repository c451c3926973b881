//! `sonocal convert` between a dataset folder and a sequence file, both ways, and
//! `calibrate` on a sequence file: the same calibration from all three; a PLUS recording
//! read as a dataset with a given geometry; bad conversions refused.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};
use std::process::Command;

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sonocal-convert-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn sonocal(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_sonocal"))
        .args(args)
        .output()
        .expect("run sonocal")
}

fn ok(o: std::process::Output) -> String {
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "{out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

fn phases(path: &Path) -> Vec<serde_json::Value> {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    v["phases"].as_array().unwrap().clone()
}

#[test]
fn folder_to_sequence_and_back_calibrates_the_same() {
    let d = scratch("roundtrip");
    let ds = d.join("ds");
    ok(sonocal(&[
        "simulate",
        p(&ds),
        "--cycles",
        "2",
        "--seed",
        "11",
    ]));
    let seq = d.join("ds.igs.mha");
    let out = ok(sonocal(&["convert", p(&ds), p(&seq)]));
    assert!(out.contains("360 frames"), "{out}");
    let back = d.join("back");
    let out = ok(sonocal(&["convert", p(&seq), p(&back)]));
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
    // calibrate on the folder, on the sequence file and on the folder written back.
    let mut results = Vec::new();
    for (name, input) in [("a", &ds), ("b", &seq), ("c", &back)] {
        let json = d.join(format!("{name}.json"));
        ok(sonocal(&[
            "calibrate",
            p(input),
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

#[test]
fn plus_recording_reads_as_a_dataset_with_a_geometry() {
    let d = scratch("plus");
    let rec = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/plus/fCal_Test_Validation_3NWires.igs.mha");
    // Without a geometry: refused, saying what is missing.
    let o = sonocal(&["convert", p(&rec), p(&d.join("nometa"))]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--meta") && err.contains("fCal_Test_Validation"),
        "{err}"
    );
    assert!(!d.join("nometa").exists(), "nothing written");
    // The paper's geometry at the recording's size.
    let mut meta = sonocal::DatasetMeta::paper_default();
    meta.image.width = 820;
    meta.image.height = 616;
    let mp = d.join("dataset.json");
    std::fs::write(&mp, sonocal::io::dataset::meta_json(&meta)).unwrap();
    let out = d.join("folder");
    let text = ok(sonocal(&["convert", p(&rec), p(&out), "--meta", p(&mp)]));
    assert!(
        text.contains("94 frames (94 in sequence 1, 0 in sequence 2)"),
        "{text}"
    );
    let ds = sonocal::io::dataset::read_dataset(&out).unwrap();
    assert_eq!(ds.frames.len(), 94);
    assert_eq!(ds.poses[0].len(), 94);
    // The first pose is PLUS's ProbeToTrackerTransform of frame 0.
    let h = sonocal::io::mha::read_header(&rec).unwrap();
    let m = h.frame_info[0]
        .transform("ProbeToTracker")
        .unwrap()
        .to_matrix();
    let pm = ds.poses[0][0].pose.matrix();
    assert!((pm - m).norm() < 1e-4, "{pm} vs {m}");
    // A geometry of another size is refused.
    let o = sonocal(&[
        "convert",
        p(&rec),
        p(&d.join("wrong")),
        "--meta",
        p(&d.join("none.json")),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let small = d.join("small.json");
    std::fs::write(
        &small,
        sonocal::io::dataset::meta_json(&sonocal::DatasetMeta::paper_default()),
    )
    .unwrap();
    let o = sonocal(&["convert", p(&rec), p(&d.join("wrong")), "--meta", p(&small)]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("820×616") && err.contains("640×480"), "{err}");
    // Two folders, or two sequence files: not a conversion.
    for (a, b) in [
        (d.join("x"), d.join("y")),
        (d.join("x.mha"), d.join("y.mha")),
    ] {
        let o = sonocal(&["convert", p(&a), p(&b)]);
        assert_eq!(o.status.code(), Some(1));
    }
}
