//! Tests of dataset.json's reader (`meta.rs`).

use super::values::edit_distance;
use super::*;
use crate::geometry::Pose;
use nalgebra::Matrix4;
use std::path::PathBuf;

#[test]
fn closest_key_is_named() {
    let v: Value =
        serde_json::json!({"ball_radius": 1.0, "image": {"mm_per_pix": [1, 1]}, "zzz_qqq_www": 1});
    let w = unknown_keys(&v);
    assert!(
        w.iter()
            .any(|w| w.contains("\"ball_radius\"") && w.contains("`ball_radius_mm`")),
        "{w:?}"
    );
    assert!(
        w.iter()
            .any(|w| w.contains("\"image.mm_per_pix\"") && w.contains("`image.mm_per_px`")),
        "{w:?}"
    );
    assert!(
        w.iter()
            .any(|w| w.contains("zzz_qqq_www") && !w.contains("did you mean")),
        "{w:?}"
    );
    assert_eq!(edit_distance("kitten", "sitting"), 3);
}

fn with(edit: impl Fn(&mut Value)) -> Result<(DatasetMeta, Vec<String>)> {
    let mut v: Value =
        serde_json::from_str(&meta_json(&DatasetMeta::paper_default())).expect("json");
    edit(&mut v);
    parse_meta_warned(Path::new("dataset.json"), &v.to_string())
}

fn angled(scale: [f64; 3]) -> Matrix4<f64> {
    let r = nalgebra::Rotation3::from_euler_angles(0.3, -0.5, 1.2);
    let mut m = Matrix4::identity();
    for c in 0..3 {
        for k in 0..3 {
            m[(k, c)] = r[(k, c)] * scale[c];
        }
    }
    m[(0, 3)] = 12.5;
    m[(1, 3)] = -40.0;
    m[(2, 3)] = 7.0;
    m
}

fn to_matrix_geometry(v: &mut Value, m: &Matrix4<f64>) {
    let img = v["image"].as_object_mut().expect("image");
    img.remove("mm_per_px");
    img.remove("origin_px");
    img.remove("probe_thickness_mm");
    v["image_to_probe"] = rows(m);
}

#[test]
fn a_probe_calibration_matrix_is_the_geometry() {
    let m = angled([0.078, 0.0736, 0.076]);
    let (meta, w) = with(|v| to_matrix_geometry(v, &m)).expect("matrix geometry");
    assert!(w.is_empty(), "{w:?}");
    assert_eq!(meta.image.map, ImageMap::Matrix(m));
    assert!((meta.image.mm_per_px[0] - 0.078).abs() < 1e-12);
    assert!((meta.image.mm_per_px[1] - 0.0736).abs() < 1e-12);
    // Written back, read back: the same geometry.
    let again = parse_meta(Path::new("d.json"), &meta_json(&meta)).expect("round trip");
    assert_eq!(again, meta);
    // 16 numbers row-major, as `sonocal nwire --json` writes it.
    let flat: Vec<f64> = (0..16).map(|i| m[(i / 4, i % 4)]).collect();
    let (meta16, _) = with(|v| {
        to_matrix_geometry(v, &m);
        v["image_to_probe"] = Value::from(flat.clone());
    })
    .expect("flat");
    assert_eq!(meta16.image, meta.image);
    // A pixel maps through the matrix at z = 0, and back.
    let p = meta.image.image_to_probe() * meta.image.pixel_point(100.0, 200.0);
    let back = meta
        .image
        .probe_to_image(&nalgebra::Vector3::new(p.x, p.y, p.z));
    assert!((back[0] - 100.0).abs() < 1e-9 && (back[1] - 200.0).abs() < 1e-9);
    assert!(back[2].abs() < 1e-9);
}

#[test]
fn a_matrix_that_is_not_a_probe_calibration_is_refused() {
    let err = |m: Matrix4<f64>| {
        with(|v| to_matrix_geometry(v, &m))
            .expect_err("refused")
            .to_string()
    };
    let mut shear = angled([0.1, 0.1, 0.1]);
    for k in 0..3 {
        shear[(k, 1)] += 0.02 * shear[(k, 0)];
    }
    let e = err(shear);
    assert!(
        e.contains("field `image_to_probe`") && e.contains("columns 1 and 2 are 1.146°"),
        "{e}"
    );
    let mut mirror = angled([0.1, 0.1, 0.1]);
    for k in 0..3 {
        mirror[(k, 2)] = -mirror[(k, 2)];
    }
    assert!(err(mirror).contains("mirrors"), "{}", err(mirror));
    let mut flat = angled([0.1, 0.1, 0.1]);
    for k in 0..3 {
        flat[(k, 2)] = 0.0;
    }
    assert!(err(flat).contains("column 3 is zero"), "{}", err(flat));
    let mut projective = angled([0.1, 0.1, 0.1]);
    projective[(3, 0)] = 0.001;
    assert!(err(projective).contains("last row"), "{}", err(projective));
    // Both maps at once: which one is meant is not guessed.
    let e = with(|v| v["image_to_probe"] = rows(&angled([0.1, 0.1, 0.1])))
        .expect_err("both")
        .to_string();
    assert!(e.contains("replaces eq. 6's three"), "{e}");
    // A pixel spacing that makes the balls too small or large for the detector names it.
    let e = err(angled([2.5, 2.5, 2.5]));
    assert!(
        e.contains("field `image_to_probe`") && e.contains("px along u"),
        "{e}"
    );
}

#[test]
fn a_tracked_bracket_and_a_measured_lag() {
    let b = Pose {
        rotation: nalgebra::UnitQuaternion::from_euler_angles(0.1, 0.2, 2.0),
        translation: nalgebra::Vector3::new(-300.0, 20.0, 1500.0),
    }
    .matrix();
    let (meta, _) = with(|v| {
        v.as_object_mut()
            .expect("top")
            .remove("bracket_origin_in_tracker_mm");
        v["tracker_to_bracket"] = rows(&b);
        v["tracker_lag_s"] = Value::from(0.065);
        v["probe_transform"] = Value::from("ProbeToReference");
    })
    .expect("bracket matrix");
    assert_eq!(meta.bracket, Bracket::Matrix(b));
    assert_eq!(meta.tracker_lag_s, 0.065);
    assert_eq!(meta.probe_transform, "ProbeToReference");
    assert_eq!(meta.tracker_time(1.0), 0.935);
    let again = parse_meta(Path::new("d.json"), &meta_json(&meta)).expect("round trip");
    assert_eq!(again, meta);
    let scaled = b * 1.01;
    let mut scaled = scaled;
    scaled[(3, 3)] = 1.0;
    let e = with(|v| {
        v.as_object_mut()
            .expect("top")
            .remove("bracket_origin_in_tracker_mm");
        v["tracker_to_bracket"] = rows(&scaled);
    })
    .expect_err("scaled")
    .to_string();
    assert!(
        e.contains("field `tracker_to_bracket`") && e.contains("not rigid"),
        "{e}"
    );
    let e = with(|v| v["tracker_to_bracket"] = rows(&b))
        .expect_err("both")
        .to_string();
    assert!(e.contains("keep one of the two"), "{e}");
    let e = with(|v| v["tracker_lag_s"] = Value::from(3.0))
        .expect_err("lag")
        .to_string();
    assert!(e.contains("field `tracker_lag_s`"), "{e}");
}

/// What dataset.json says of its lag: absent, unknown; alone, exact; with its interval,
/// within it — each read back as written; an interval without the lag, or not holding it,
/// refused by field.
#[test]
fn the_lag_known_as_dataset_json_says() {
    use crate::recording::LagKnown;
    let (meta, _) = with(|v| {
        v.as_object_mut().expect("top").remove("tracker_lag_s");
    })
    .expect("no lag");
    assert_eq!(meta.tracker_lag_known, LagKnown::Unknown);
    assert!(
        !meta_json(&meta).contains("tracker_lag"),
        "unknown stays unsaid"
    );
    let (meta, _) = with(|v| v["tracker_lag_s"] = Value::from(0.0)).expect("lag 0");
    assert_eq!(meta.tracker_lag_known, LagKnown::Given);
    let again = parse_meta(Path::new("d.json"), &meta_json(&meta)).expect("round trip");
    assert_eq!(
        again.tracker_lag_known,
        LagKnown::Given,
        "a given 0 is written"
    );
    let (meta, _) = with(|v| {
        v["tracker_lag_s"] = Value::from(0.065);
        v["tracker_lag_ci95_s"] = serde_json::json!([0.049, 0.079]);
    })
    .expect("with its interval");
    assert_eq!(meta.tracker_lag_known, LagKnown::Within([0.049, 0.079]));
    let again = parse_meta(Path::new("d.json"), &meta_json(&meta)).expect("round trip");
    assert_eq!(again, meta);
    assert_eq!(
        meta.tracker_lag_known.shifted(0.065),
        LagKnown::Within([0.049 - 0.065, 0.079 - 0.065])
    );
    for bad in [
        serde_json::json!([0.07, 0.09]),
        serde_json::json!([0.08, 0.05]),
        serde_json::json!([-2.0, 0.1]),
    ] {
        let e = with(|v| {
            v["tracker_lag_s"] = Value::from(0.065);
            v["tracker_lag_ci95_s"] = bad.clone();
        })
        .expect_err("a bad interval")
        .to_string();
        assert!(e.contains("field `tracker_lag_ci95_s`"), "{bad}: {e}");
    }
    let e = with(|v| {
        v.as_object_mut().expect("top").remove("tracker_lag_s");
        v["tracker_lag_ci95_s"] = serde_json::json!([0.0, 0.1]);
    })
    .expect_err("an interval alone")
    .to_string();
    assert!(
        e.contains("field `tracker_lag_ci95_s`") && e.contains("tracker_lag_s"),
        "{e}"
    );
}

#[test]
fn recordings_name_both_curves_inside_the_folder() {
    let (meta, _) = with(|v| {
        v["recordings"] = serde_json::json!({"1": "c1.igs.mha",
            "2": {"video": "v.igs.mha", "tracker": "sub/t.igs.mha"}})
    })
    .expect("recordings");
    let r = meta.recordings.clone().expect("some");
    assert_eq!(r[0].video, PathBuf::from("c1.igs.mha"));
    assert_eq!(r[1].tracker, Some(PathBuf::from("sub/t.igs.mha")));
    let again = parse_meta(Path::new("d.json"), &meta_json(&meta)).expect("round trip");
    assert_eq!(again, meta);
    for (bad, says) in [
        (
            serde_json::json!({"1": "c1.igs.mha"}),
            "no recording for curve 2",
        ),
        (
            serde_json::json!({"1": "a", "2": "b", "3": "c"}),
            "curve \"3\"",
        ),
        (serde_json::json!({"1": "../a.mha", "2": "b"}), "inside it"),
        (
            serde_json::json!({"1": "/abs/a.mha", "2": "b"}),
            "inside it",
        ),
        (
            serde_json::json!({"1": {"video": "a", "trakcer": "t"}, "2": "b"}),
            "\"trakcer\"",
        ),
        (serde_json::json!(["a", "b"]), "must be an object"),
    ] {
        let e = with(|v| v["recordings"] = bad.clone())
            .expect_err("refused")
            .to_string();
        assert!(e.contains("field `recordings`") && e.contains(says), "{e}");
    }
}

#[test]
fn transform_names() {
    assert_eq!(
        transform_name("ProbeToReference").unwrap(),
        "ProbeToReference"
    );
    assert_eq!(
        transform_name("ProbeToReferenceTransform").unwrap(),
        "ProbeToReference"
    );
    for bad in [
        "",
        "Probe",
        "ToReference",
        "ProbeTo",
        "Probe To Ref",
        "1ToX",
    ] {
        assert!(transform_name(bad).is_err(), "{bad}");
    }
}

#[test]
fn breathing_phase_rules() {
    let (m, _) = with(|_| {}).expect("no breathing");
    assert_eq!(m.breathing, PhaseRule::Index);
    let (m, w) = with(|v| v["breathing"] = serde_json::json!({"phase": "motion"})).expect("motion");
    assert_eq!(m.breathing, PhaseRule::Motion);
    assert!(w.is_empty(), "{w:?}");
    // Written back as read.
    let again = parse_meta(Path::new("dataset.json"), &meta_json(&m)).expect("again");
    assert_eq!(again.breathing, PhaseRule::Motion);
    let e = with(|v| v["breathing"] = serde_json::json!({"phase": "breath"}))
        .expect_err("unknown rule")
        .to_string();
    assert!(
        e.contains("`breathing`") && e.contains("\"motion\"") && e.contains("\"signal\""),
        "{e}"
    );
    let e = with(|v| v["breathing"] = serde_json::json!({"phase": "motion", "signal": "b.csv"}))
        .expect_err("signal without its rule")
        .to_string();
    assert!(e.contains("`signal` is given with phase \"motion\""), "{e}");
    let e = with(|v| v["breathing"] = serde_json::json!("motion"))
        .expect_err("not an object")
        .to_string();
    assert!(e.contains("must be an object"), "{e}");
    let (_, w) = with(|v| v["breathing"] = serde_json::json!({"phase": "index", "phases": 2}))
        .expect("an unknown key inside");
    assert!(
        w.iter()
            .any(|w| w.contains("breathing.phases") && w.contains("`breathing.phase`")),
        "{w:?}"
    );
}

#[test]
fn a_breathing_signal_is_read_beside_dataset_json() {
    let dir = std::env::temp_dir().join(format!("sonocal-meta-breathing-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    // Removed however the test ends.
    struct Gone(PathBuf);
    impl Drop for Gone {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
    let _gone = Gone(dir.clone());
    let path = dir.join("dataset.json");
    let text = |signal: Option<&str>| {
        let mut v: Value =
            serde_json::from_str(&meta_json(&DatasetMeta::paper_default())).expect("json");
        v["breathing"] = match signal {
            Some(s) => serde_json::json!({"phase": "signal", "signal": s}),
            None => serde_json::json!({"phase": "signal"}),
        };
        v.to_string()
    };
    {
        // Missing: named.
        let e = parse_meta(&path, &text(None))
            .expect_err("missing")
            .to_string();
        assert!(
            e.contains("breathing.csv") && e.contains("does not exist"),
            "{e}"
        );
        let e = parse_meta(&path, &text(Some("../x.csv")))
            .expect_err("outside")
            .to_string();
        assert!(e.contains("inside it"), "{e}");
        std::fs::write(
            dir.join("breathing.csv"),
            "timestamp_s,value\n0,1\n0.04,2\n0.08,1.5\n",
        )
        .expect("write");
        let m = parse_meta(&path, &text(None)).expect("signal");
        let PhaseRule::Signal { file, samples } = &m.breathing else {
            panic!("{:?}", m.breathing)
        };
        assert_eq!(file, &PathBuf::from("breathing.csv"));
        assert_eq!(samples.as_slice(), &[[0.0, 1.0], [0.04, 2.0], [0.08, 1.5]]);
        for (body, want) in [
            ("time,value\n0,1\n1,2\n", "line 1"),
            ("timestamp_s,value\n0,1\n0,2\n", "line 3"),
            ("timestamp_s,value\n0,1\n1,nan\n", "line 3"),
            ("timestamp_s,value\n0,1\n1,2,3\n", "line 3"),
            ("timestamp_s,value\n0,1\n", "fewer than two"),
        ] {
            std::fs::write(dir.join("belt.csv"), body).expect("write");
            let e = parse_meta(&path, &text(Some("belt.csv")))
                .expect_err(body)
                .to_string();
            assert!(e.contains("belt.csv") && e.contains(want), "{body:?}: {e}");
        }
    }
}
