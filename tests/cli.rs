//! The command line as scripts call it: exit status, one-line errors that name the file
//! and line or frame, nothing half-written, and results that validate against the schema.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::path::Path;
use std::process::Command;

use sonocal::dataset::DatasetMeta;
use sonocal::io::dataset::meta_json;
use sonocal::GrayImage;

use common::{scratch, sonocal, tiny_dataset, validate};

fn replace_line(path: &Path, line: usize, text: &str) {
    let s = std::fs::read_to_string(path).expect("read");
    let mut lines: Vec<String> = s.lines().map(String::from).collect();
    lines[line - 1] = text.to_string();
    std::fs::write(path, lines.join("\n") + "\n").expect("write");
}

/// Runs `calibrate` on a broken dataset: status 1, one line on stderr containing `needle`,
/// and the previous result file left as it was.
fn expect_refused(dir: &Path, needles: &[&str]) {
    let out = dir.join("previous.json");
    std::fs::write(&out, "{\"previous\": true}").expect("previous result");
    let o = sonocal(&[
        "calibrate",
        dir.to_str().expect("utf8"),
        "--json",
        out.to_str().expect("utf8"),
        "--force",
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    let lines: Vec<&str> = stderr
        .lines()
        .filter(|l| !l.starts_with("backend:"))
        .collect();
    assert_eq!(o.status.code(), Some(1), "stderr: {stderr}");
    assert_eq!(lines.len(), 1, "expected one line, got: {stderr}");
    for n in needles {
        assert!(
            lines[0].contains(n),
            "{:?} does not mention {n:?}",
            lines[0]
        );
    }
    assert_eq!(
        std::fs::read_to_string(&out).expect("previous"),
        "{\"previous\": true}"
    );
    let leftovers: Vec<_> = std::fs::read_dir(dir)
        .expect("dir")
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp-"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}

/// A dataset whose frames show none of its markers solves no phase: an error naming
/// what was found against what dataset.json expects, and no result written (it was
/// exit 0 with a result of unsolved phases).
#[test]
fn frames_without_markers_are_refused_with_the_reason() {
    let d = scratch("ok");
    tiny_dataset(&d);
    expect_refused(
        &d,
        &[
            "no phase could be solved",
            "found 0 of the 16 markers dataset.json expects in 4 frames",
        ],
    );
}

/// A dataset with one sequence calibrates, says that every phase rests on one curve, and
/// its verdict is `fail` (exit 3, the result written): the method pairs the two curves.
#[test]
fn one_sequence_is_warned() {
    let d = scratch("oneseq");
    common::simulated(&d);
    let text = std::fs::read_to_string(d.join("frames.csv")).expect("frames.csv");
    let kept: Vec<&str> = text.lines().filter(|l| !l.starts_with("2,")).collect();
    std::fs::write(d.join("frames.csv"), kept.join("\n") + "\n").expect("w");
    let out = d.join("r.json");
    let o = sonocal(&[
        "calibrate",
        d.to_str().expect("utf8"),
        "--json",
        out.to_str().expect("utf8"),
    ]);
    assert_eq!(
        o.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).expect("result")).expect("json");
    assert_eq!(v["verdict"]["status"], "fail", "{}", v["verdict"]);
    let warnings = v["warnings"].as_array().expect("warnings");
    assert!(
        warnings.iter().any(|w| w
            .as_str()
            .is_some_and(|w| w.contains("sequence 2 (curve C2) has no frames"))),
        "{warnings:?}"
    );
}

#[test]
fn missing_dataset_json() {
    let d = scratch("nojson");
    tiny_dataset(&d);
    std::fs::remove_file(d.join("dataset.json")).expect("rm");
    expect_refused(&d, &["dataset.json"]);
}

#[test]
fn malformed_dataset_json() {
    let d = scratch("badjson");
    tiny_dataset(&d);
    std::fs::write(
        d.join("dataset.json"),
        "{\n  \"format\": \"sonocal-dataset/1\",\n  \"image\": {\n",
    )
    .expect("w");
    expect_refused(&d, &["dataset.json line"]);
}

#[test]
fn dataset_json_missing_key() {
    let d = scratch("nokey");
    tiny_dataset(&d);
    let s = std::fs::read_to_string(d.join("dataset.json"))
        .expect("r")
        .replace("\"fps\"", "\"frames_per_second\"");
    std::fs::write(d.join("dataset.json"), s).expect("w");
    expect_refused(&d, &["dataset.json", "fps"]);
}

/// `ball_radius_mm` ≤ 0, not a number, NaN or above 10 mm is refused, naming the key.
#[test]
fn ball_radius_out_of_range_names_the_key() {
    for (k, bad) in ["0", "-1", "10.5", "\"1.0\"", "NaN", "1e999"]
        .iter()
        .enumerate()
    {
        let d = scratch(&format!("radius{k}"));
        tiny_dataset(&d);
        let s = std::fs::read_to_string(d.join("dataset.json")).expect("r");
        assert!(s.contains("\"ball_radius_mm\": 1.0"), "{s}");
        let s = s.replace(
            "\"ball_radius_mm\": 1.0",
            &format!("\"ball_radius_mm\": {bad}"),
        );
        std::fs::write(d.join("dataset.json"), s).expect("w");
        expect_refused(&d, &["dataset.json", "ball_radius_mm"]);
    }
}

#[test]
fn frame_listed_but_absent() {
    let d = scratch("absent");
    tiny_dataset(&d);
    std::fs::remove_file(d.join("frames/s1_1.png")).expect("rm");
    expect_refused(&d, &["frames.csv line 3", "s1_1.png"]);
}

/// A frame file outside the dataset folder (absolute, `..`, or a symlink out) is refused
/// naming the line (issue #11: `/etc/passwd` was opened).
#[test]
fn frame_paths_stay_inside_the_dataset() {
    for (k, file) in ["/etc/passwd", "../outside.png", "frames/../../outside.png"]
        .iter()
        .enumerate()
    {
        let d = scratch(&format!("escape{k}"));
        tiny_dataset(&d);
        replace_line(&d.join("frames.csv"), 2, &format!("1,0,0.1,{file}"));
        expect_refused(&d, &["frames.csv line 2", "inside the dataset folder"]);
    }
    let outside = scratch("escape-target");
    tiny_dataset(&outside);
    let d = scratch("escape-link");
    tiny_dataset(&d);
    std::fs::remove_file(d.join("frames/s1_0.png")).expect("rm");
    std::os::unix::fs::symlink(outside.join("frames/s1_0.png"), d.join("frames/s1_0.png"))
        .expect("symlink");
    expect_refused(
        &d,
        &["frames.csv line 2", "leads out of the dataset folder"],
    );
}

#[test]
fn images_of_mixed_sizes() {
    let d = scratch("mixed");
    tiny_dataset(&d);
    let small = sonocal::io::png::encode_gray8(&GrayImage::new(32, 48)).expect("png");
    std::fs::write(d.join("frames/s2_0.png"), small).expect("w");
    expect_refused(&d, &["s2_0.png", "frame 0", "32×48"]);
}

#[test]
fn non_8bit_png() {
    let d = scratch("16bit");
    tiny_dataset(&d);
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, 64, 48);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Sixteen);
        let mut w = enc.write_header().expect("header");
        w.write_image_data(&vec![0u8; 64 * 48 * 2]).expect("data");
    }
    std::fs::write(d.join("frames/s1_0.png"), bytes).expect("w");
    expect_refused(&d, &["s1_0.png", "8-bit"]);
}

#[test]
fn nan_pose() {
    let d = scratch("nan");
    tiny_dataset(&d);
    replace_line(
        &d.join("poses.csv"),
        4,
        "1,0.05,NaN,-0.3791,0.7014,0.1651,224.74,-206.98,-2230.78",
    );
    expect_refused(&d, &["poses.csv line 4", "qw"]);
}

#[test]
fn pose_that_does_not_parse() {
    let d = scratch("parse");
    tiny_dataset(&d);
    replace_line(
        &d.join("poses.csv"),
        5,
        "1,0.0666,0.5822,-0.3791,0.7014,0.1651,224.74,abc,-2230.78",
    );
    expect_refused(&d, &["poses.csv line 5", "ty"]);
}

#[test]
fn quaternion_far_from_unit() {
    let d = scratch("quat");
    tiny_dataset(&d);
    replace_line(
        &d.join("poses.csv"),
        3,
        "1,0.0166,0.7,-0.3791,0.7014,0.1651,224.74,-206.98,-2230.78",
    );
    expect_refused(&d, &["poses.csv line 3", "quaternion norm"]);
}

#[test]
fn timestamps_out_of_order() {
    let d = scratch("order");
    tiny_dataset(&d);
    replace_line(&d.join("frames.csv"), 3, "1,1,0.05,frames/s1_1.png");
    expect_refused(&d, &["frames.csv line 3", "out of order"]);
    let d = scratch("order2");
    tiny_dataset(&d);
    replace_line(
        &d.join("poses.csv"),
        6,
        "1,0.01,0.5822,-0.3791,0.7014,0.1651,224.74,-206.98,-2230.78",
    );
    expect_refused(&d, &["poses.csv line 6", "not after"]);
}

/// A frame the tracker does not cover is left out with a warning naming it (a tracker that
/// started late or stopped early costs its frames, not the recording); a sequence none of
/// whose frames is covered is refused, naming its first frame.
#[test]
fn frame_with_no_pose_within_reach() {
    let d = scratch("reach");
    tiny_dataset(&d);
    replace_line(&d.join("frames.csv"), 5, "2,1,3.5,frames/s2_1.png");
    let o = sonocal(&["calibrate", d.to_str().expect("utf8")]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("warning: 1 frames have no tracker pose")
            && stderr.contains("s2 f1")
            && stderr.contains("no tracker pose within reach"),
        "{stderr}"
    );
    assert_ne!(o.status.code(), Some(2), "{stderr}");
    let d = scratch("reach-all");
    tiny_dataset(&d);
    replace_line(&d.join("frames.csv"), 4, "2,0,3.4,frames/s2_0.png");
    replace_line(&d.join("frames.csv"), 5, "2,1,3.5,frames/s2_1.png");
    expect_refused(
        &d,
        &[
            "sequence 2 frame 0",
            "none of sequence 2's 2 frames has a tracker pose",
        ],
    );
}

#[test]
fn bad_usage_exits_2() {
    assert_eq!(sonocal(&["calibrate"]).status.code(), Some(2));
    assert_eq!(
        sonocal(&["calibrate", "x", "--fitness", "best"])
            .status
            .code(),
        Some(2)
    );
    assert_eq!(sonocal(&["frobnicate"]).status.code(), Some(2));
    // Numbers out of range are usage errors too, caught by the parser before any work
    // (issue #11: some exited 1 after the work, `--idle-exit NaN` panicked).
    for args in [
        &["demo", "--cycles", "0"][..],
        &["demo", "--cycles", "1"],
        &["simulate", "x", "--cycles", "0"],
        &["bench", "--repeat", "0"],
        &["serve", "d", "--idle-exit", "NaN"],
        &["serve", "d", "--idle-exit", "inf"],
        &["serve", "d", "--idle-exit", "1e300"],
        &["serve", "d", "--idle-exit", "-1"],
        &["serve", "d", "--cycles", "0"],
        &["simulate", "x", "--lag", "2"],
        &["simulate", "x", "--lag", "NaNms"],
        &["simulate", "x", "--ball-radius", "0"],
        &["simulate", "x", "--sweep", "-1"],
        &["acquire", "--simulate", "--rate", "1e-300"],
        &["acquire", "--simulate", "--repeat", "0"],
        &["watch", "--phases", "0"],
        &["orb", "x.png", "--json", "y", "--nfeatures", "0"],
    ] {
        let o = sonocal(args);
        assert_eq!(
            o.status.code(),
            Some(2),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    let o = sonocal(&["calibrate", "x", "--estimate", "offset,drift"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("drift"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for cmd in ["demo", "simulate", "calibrate", "orb", "paper", "bench"] {
        let o = sonocal(&[cmd, "--help"]);
        assert!(
            o.status.success() && String::from_utf8_lossy(&o.stdout).contains("Usage"),
            "{cmd} --help"
        );
    }
}

/// `sonocal bench` prints the table and writes it as JSON: every stage timed on the CPU,
/// and on the GPU when an adapter exists (with its ratio to the CPU).
#[test]
fn bench_writes_its_table_as_json() {
    let d = scratch("bench");
    let out = d.join("bench.json");
    // Under SONOCAL_REQUIRE_GPU=1 a missing adapter fails here instead of benching the CPU.
    let gpu = common::gpu().is_some();
    let backend = if gpu { "gpu" } else { "cpu" };
    let o = sonocal(&[
        "bench",
        "--repeat",
        "1",
        "--orb-frames",
        "2",
        "--backend",
        backend,
        "--json",
        out.to_str().expect("utf8"),
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains("ms/cycle") && stdout.contains("frames/s"),
        "{stdout}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).expect("bench.json")).expect("json");
    assert_eq!(json["format"], "sonocal-bench-1");
    // The OpenIGTLink bridge's rows: decode, throughput, latency.
    let g = &json["igtl"];
    assert!(
        g["decode_ms_median"].as_f64().is_some_and(|v| v > 0.0),
        "{g}"
    );
    assert!(g["frames_per_s"].as_f64().is_some_and(|v| v > 0.0), "{g}");
    assert!(
        g["latency"]["p99_us"].as_f64().is_some_and(|v| v > 0.0),
        "{g}"
    );
    let lost = g["frames_lost"].as_u64().expect("frames_lost");
    assert!(lost <= g["frames"].as_u64().expect("frames"), "{g}");
    assert!(stdout.contains("OpenIGTLink bridge"), "{stdout}");
    // Publishing results: a client that stops reading is dropped within the run (paced or
    // in the unpaced calls after); a reading one never while the calls are paced. (Unpaced,
    // on a busy machine, a reader whose thread is not scheduled can fall behind as far as
    // the stalled one and go with it: the fill measures cost, not who keeps up.)
    let rs = g["result_server"].as_array().expect("result_server");
    assert_eq!(rs.len(), 4, "{g}");
    let dropped = |r: &serde_json::Value| r["dropped_slow"].as_u64().expect("dropped_slow");
    assert_eq!(dropped(&rs[0]) + dropped(&rs[1]), 0, "{g}");
    assert!(dropped(&rs[2]) <= 1, "{g}");
    assert!(
        (1..=2).contains(&(dropped(&rs[2]) + dropped(&rs[3]))),
        "{g}"
    );
    let rows = json["rows"].as_array().expect("rows");
    for stage in ["markers", "swarm", "cycle", "orb10"] {
        let on: Vec<&str> = rows
            .iter()
            .filter(|r| r["stage"] == stage)
            .map(|r| r["backend"].as_str().expect("backend"))
            .collect();
        let want: &[&str] = if gpu { &["cpu", "gpu"] } else { &["cpu"] };
        assert_eq!(on, want, "{stage}");
    }
    for r in rows {
        assert!(r["ms_per_run"].as_f64().expect("ms") > 0.0, "{r}");
        if r["backend"] == "gpu" && r["stage"] != "submission" {
            assert!(r["gpu_over_cpu"].as_f64().expect("ratio") > 0.0, "{r}");
            assert!(r["frames_per_s"].as_f64().expect("fps") > 0.0, "{r}");
        }
    }
    assert_eq!(json["machine"]["gpu_adapter"].is_string(), gpu);
    // The transport and the machine's wake-up floor under it, each measured.
    let t = &json["transport"];
    assert!(t["samples"].as_u64().expect("samples") > 0, "{t}");
    for l in [t, &t["floor_futex"], &t["floor_unix_datagram"]] {
        let (p50, p99) = (
            l["p50_us"].as_f64().expect("p50"),
            l["p99_us"].as_f64().expect("p99"),
        );
        assert!(p50 > 0.0 && p99 >= p50, "{l}");
    }
    assert!(
        stdout.contains("floor, waking a sleeping thread"),
        "{stdout}"
    );
}

/// Without `XDG_RUNTIME_DIR`, probing the adapter (`--backend auto`) must not make Mesa
/// print an error a user would read as sonocal's.
#[test]
fn no_driver_noise_without_a_runtime_dir() {
    let d = scratch("xdg");
    common::simulated(&d);
    let o = Command::new(env!("CARGO_BIN_EXE_sonocal"))
        .args(["calibrate", d.to_str().expect("utf8")])
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .expect("run");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(!stderr.contains("XDG_RUNTIME_DIR"), "{stderr}");
}

#[test]
fn gpu_backend_without_adapter_is_a_clear_error() {
    let d = scratch("gpu");
    tiny_dataset(&d);
    // No Vulkan driver to be found: no adapter.
    let o = Command::new(env!("CARGO_BIN_EXE_sonocal"))
        .args(["calibrate", d.to_str().expect("utf8"), "--backend", "gpu"])
        .env("VK_ICD_FILENAMES", "/nonexistent.json")
        .env("VK_DRIVER_FILES", "/nonexistent.json")
        .output()
        .expect("run");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("--backend gpu") && stderr.contains("no GPU adapter"),
        "{stderr}"
    );
}

#[test]
fn orb_command_matches_library() {
    let d = scratch("orb");
    let img = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/orb/speckle_a.png");
    let out = d.join("orb.json");
    let o = sonocal(&[
        "orb",
        img.to_str().expect("utf8"),
        "--nfeatures",
        "10",
        "--json",
        out.to_str().expect("utf8"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).expect("json")).expect("json");
    let lib = sonocal::detect::orb::detect_and_compute(
        &sonocal::io::png::read_gray8(&img).expect("png"),
        10,
    );
    let kps = v["keypoints"].as_array().expect("kps");
    assert_eq!(kps.len(), lib.keypoints.len());
    for (k, l) in kps.iter().zip(&lib.keypoints) {
        assert_eq!(k["x"].as_f64().expect("x") as f32, l.x);
        assert_eq!(k["angle"].as_f64().expect("angle") as f32, l.angle);
    }
    assert_eq!(v["descriptors"].as_array().expect("d").len(), kps.len());
    // The GPU path writes the same descriptors (where an adapter exists).
    let out_gpu = d.join("orb_gpu.json");
    let o = sonocal(&[
        "orb",
        img.to_str().expect("utf8"),
        "--nfeatures",
        "10",
        "--json",
        out_gpu.to_str().expect("utf8"),
        "--backend",
        "gpu",
    ]);
    if o.status.success() {
        let g: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&out_gpu).expect("json")).expect("json");
        let mut a: Vec<String> = v["descriptors"]
            .as_array()
            .expect("d")
            .iter()
            .map(|x| x.to_string())
            .collect();
        let mut b: Vec<String> = g["descriptors"]
            .as_array()
            .expect("d")
            .iter()
            .map(|x| x.to_string())
            .collect();
        a.sort();
        b.sort();
        assert_eq!(a, b);
    } else {
        assert!(
            std::env::var("SONOCAL_REQUIRE_GPU")
                .map(|v| v != "1")
                .unwrap_or(true),
            "{}",
            String::from_utf8_lossy(&o.stderr)
        );
        eprintln!(
            "skipping the GPU half: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
}

/// dataset.json: what sonocal writes validates against `schema/dataset.schema.json`, the
/// schema names exactly the keys the reader takes, and docs/formats.md documents each
/// (issue #11: the format must ship with the project).
#[test]
fn dataset_json_schema_reader_and_docs_agree() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let schema: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root.join("schema/dataset.schema.json")).expect("schema"),
    )
    .expect("schema json");
    // Both geometries: eq. 6 and 4 with every optional key (written only when not the
    // default), and a probe calibration's matrix with a tracked bracket.
    let mut meta = DatasetMeta::paper_default();
    meta.max_pose_gap_s = 0.05;
    meta.tracker_lag_s = 0.02;
    meta.tracker_lag_known = sonocal::recording::LagKnown::Within([0.01, 0.03]);
    meta.probe_transform = "ProbeToReference".into();
    meta.breathing = sonocal::recording::PhaseRule::Signal {
        file: "belt.csv".into(),
        samples: std::sync::Arc::new(vec![[0.0, 1.0], [0.1, 2.0]]),
    };
    let mut angled = DatasetMeta::paper_default();
    let mut m = nalgebra::Matrix4::identity() * 0.1;
    m[(3, 3)] = 1.0;
    angled.image = sonocal::geometry::ImageGeometry::from_matrix(640, 480, m).expect("matrix");
    angled.bracket = sonocal::geometry::Bracket::Matrix(nalgebra::Matrix4::identity());
    angled.recordings = Some([
        sonocal::dataset::Recording {
            video: "c1.igs.mha".into(),
            tracker: None,
        },
        sonocal::dataset::Recording {
            video: "c2_video.igs.mha".into(),
            tracker: Some("c2_tracker.igs.mha".into()),
        },
    ]);
    let validator = jsonschema::validator_for(&schema).expect("valid schema");
    let mut written = serde_json::json!({});
    for meta in [&meta, &angled] {
        let one: serde_json::Value = serde_json::from_str(&meta_json(meta)).expect("json");
        assert!(validator.is_valid(&one), "{one}");
        json_merge(&mut written, &one);
    }
    fn json_merge(into: &mut serde_json::Value, from: &serde_json::Value) {
        match (into, from) {
            (serde_json::Value::Object(a), serde_json::Value::Object(b)) => {
                for (k, v) in b {
                    json_merge(a.entry(k.clone()).or_insert(serde_json::Value::Null), v);
                }
            }
            (slot, v) => {
                if slot.is_null() {
                    *slot = v.clone();
                }
            }
        }
    }
    // Keys, dotted, of what is written and of the schema.
    fn keys(v: &serde_json::Value, prefix: &str, out: &mut Vec<String>, schema: bool) {
        let map = if schema {
            v.get("properties").and_then(|p| p.as_object())
        } else {
            v.as_object()
        };
        for (k, sub) in map.into_iter().flatten() {
            let name = format!("{prefix}{k}");
            out.push(name.clone());
            // `recordings` is keyed by curve, its values file names: a leaf, documented whole.
            let nested = name != "recordings"
                && if schema {
                    sub.get("properties").is_some()
                } else {
                    sub.is_object()
                };
            if nested {
                keys(sub, &format!("{name}."), out, schema);
            }
        }
    }
    let (mut a, mut b) = (Vec::new(), Vec::new());
    keys(&written, "", &mut a, false);
    keys(&schema, "", &mut b, true);
    a.sort();
    b.sort();
    assert_eq!(a, b, "written keys vs schema keys");
    // The reader refuses what the schema refuses (a sample of each bound) ...
    let d = scratch("schema");
    tiny_dataset(&d);
    for (key, bad) in [
        ("\"fps\": 30.0", "\"fps\": 0"),
        ("\"frames_per_cycle\": 2", "\"frames_per_cycle\": 0"),
        ("\"probe_thickness_mm\": 9.0", "\"probe_thickness_mm\": -1"),
        // Finite but absurd: calibrated into NaN and exit 0 before (issue #11).
        ("-2217.08", "-1e308"),
        ("\"fps\": 30.0", "\"fps\": 1e300"),
    ] {
        let text = std::fs::read_to_string(d.join("dataset.json")).expect("r");
        assert!(text.contains(key), "{key} in {text}");
        let broken = text.replace(key, bad);
        let v: serde_json::Value = serde_json::from_str(&broken).expect("json");
        assert!(!validator.is_valid(&v), "schema accepts {bad}");
        assert!(
            sonocal::io::dataset::parse_meta(&d.join("dataset.json"), &broken).is_err(),
            "reader accepts {bad}"
        );
    }
    // ... and every key is documented.
    let docs = std::fs::read_to_string(root.join("docs/formats.md")).expect("docs/formats.md");
    let leaves = b
        .iter()
        .filter(|k| !b.iter().any(|o| o.starts_with(&format!("{k}."))));
    for k in leaves {
        assert!(
            docs.contains(&format!("`{k}`")),
            "docs/formats.md does not document `{k}`"
        );
    }
}

/// `simulate` then `calibrate` from the folder: the result validates against the schema
/// and carries truth and both protocols.
#[test]
fn simulate_then_calibrate_validates_against_schema() {
    let d = scratch("sim");
    let ds = d.join("ds");
    let o = sonocal(&[
        "simulate",
        ds.to_str().expect("utf8"),
        "--cycles",
        "2",
        "--seed",
        "4",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Refuses to overwrite a dataset.
    assert_eq!(
        sonocal(&["simulate", ds.to_str().expect("utf8")])
            .status
            .code(),
        Some(1)
    );
    let out = d.join("result.json");
    let fig = d.join("theta.png");
    let o = sonocal(&[
        "calibrate",
        ds.to_str().expect("utf8"),
        "--json",
        out.to_str().expect("utf8"),
        "--figure",
        fig.to_str().expect("utf8"),
        "--seed",
        "4",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).expect("result")).expect("json");
    validate(&v);
    assert_eq!(v["phases"].as_array().expect("phases").len(), 180);
    assert!(
        v["evaluation"]["cross_cycle"]["tre_mm"]
            .as_f64()
            .expect("cross")
            < 0.5
    );
    assert!(v["truth"]["recall"].as_f64().expect("recall") == 1.0);
    assert_eq!(v["verdict"]["status"], "ok", "{}", v["verdict"]);
    // A misspelt key: warned with the key meant, and the verdict says to check.
    let meta = std::fs::read_to_string(ds.join("dataset.json")).expect("dataset.json");
    let mut m: serde_json::Value = serde_json::from_str(&meta).expect("json");
    m["ball_radius"] = serde_json::json!(1.0);
    std::fs::write(ds.join("dataset.json"), m.to_string()).expect("write");
    let o = sonocal(&[
        "calibrate",
        ds.to_str().expect("utf8"),
        "--estimate",
        "none",
    ]);
    std::fs::write(ds.join("dataset.json"), &meta).expect("restore");
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("verdict: check")
            && stdout
                .contains("unknown key \"ball_radius\" is ignored; did you mean `ball_radius_mm`?"),
        "{stdout}"
    );
    let png = sonocal::io::png::decode_gray8(std::io::BufReader::new(
        std::fs::File::open(&fig).expect("fig"),
    ));
    assert!(png.is_err(), "the figure is RGB, not a grayscale frame");
    assert!(std::fs::metadata(&fig).expect("fig").len() > 1000);
    // The paper's choices are one flag away and say so in the result.
    let out2 = d.join("paper.json");
    let o = sonocal(&[
        "calibrate",
        ds.to_str().expect("utf8"),
        "--detector",
        "orb",
        "--fitness",
        "paper",
        "--rotation",
        "paper",
        "--json",
        out2.to_str().expect("utf8"),
    ]);
    // On this phantom the paper's ORB finds almost none of the balls: its verdict is
    // `fail`, said last, exit 3 — with the result written, to see why.
    assert_eq!(
        o.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    let last = stdout.lines().rfind(|l| !l.starts_with("  ")).unwrap_or("");
    assert!(last.starts_with("verdict: fail"), "{stdout}");
    let p: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out2).expect("result")).expect("json");
    validate(&p);
    assert_eq!(p["verdict"]["status"], "fail", "{}", p["verdict"]);
    assert_eq!(
        (
            p["detector"].as_str(),
            p["fitness_mode"].as_str(),
            p["rotation_mode"].as_str()
        ),
        (Some("orb"), Some("paper"), Some("paper"))
    );
}

#[test]
fn absurd_sizes_are_refused_not_allocated() {
    let d = scratch("huge");
    tiny_dataset(&d);
    replace_line(&d.join("frames.csv"), 2, "1,4000000000,0.1,frames/s1_0.png");
    expect_refused(&d, &["frames.csv line 2", "frame"]);
    let d = scratch("hugefpc");
    tiny_dataset(&d);
    let s = std::fs::read_to_string(d.join("dataset.json"))
        .expect("r")
        .replace(
            "\"frames_per_cycle\": 2",
            "\"frames_per_cycle\": 4000000000",
        );
    std::fs::write(d.join("dataset.json"), s).expect("w");
    expect_refused(&d, &["dataset.json", "frames_per_cycle"]);
}
