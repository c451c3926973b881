//! The commands the README lists that had no test of their own (issue #11): the headline
//! non-live `demo` with `--keep-data`, `calibrate --no-refine`, `convert --uncompressed`,
//! and `watch` printing what `serve` publishes from `acquire --simulate`.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::io::{BufRead, BufReader};
use std::process::Stdio;
use std::time::Duration;

use common::live::{bin, start_serve, Watchdog};
use common::{json, ok, p, scratch, sonocal, validate};

/// `sonocal demo` (the README's main job): the tables on stdout, `result.json` (with the
/// demo's Table 4) and `result_paper_method.json` valid against the schema, `theta.png`;
/// with `--keep-data` the simulated dataset kept in OUT/dataset and calibratable.
#[test]
fn demo_writes_its_tables_results_and_figure() {
    let d = scratch("demo");
    let out = d.join("out");
    let o = sonocal(&["demo", "--out", p(&out), "--backend", "cpu", "--keep-data"]);
    let stdout = ok(&o);
    for needle in [
        "Table 3",
        "Table 4",
        "The paper's method on the same frames",
        "demo finished in",
    ] {
        assert!(stdout.contains(needle), "{needle} missing from:\n{stdout}");
    }
    let result = json(&out.join("result.json"));
    validate(&result);
    assert_eq!(result["phases"].as_array().expect("phases").len(), 180);
    let rows = result["demo"]["table4"].as_array().expect("table4");
    assert!(rows.iter().any(|r| r["source"] != "paper"), "{rows:?}");
    assert!(result["truth"]["recall"].as_f64().expect("recall") > 0.99);
    let paper = json(&out.join("result_paper_method.json"));
    validate(&paper);
    assert_eq!(paper["detector"], "orb");
    assert!(std::fs::read(out.join("theta.png"))
        .expect("theta.png")
        .starts_with(b"\x89PNG"));
    // The kept dataset is a dataset: calibrating it gives the demo's answer.
    let again = d.join("again.json");
    ok(&sonocal(&[
        "calibrate",
        p(&out.join("dataset")),
        "--backend",
        "cpu",
        "--json",
        p(&again),
    ]));
    let again = json(&again);
    assert_eq!(
        again["evaluation"]["cross_cycle"]["cr_mm"],
        result["evaluation"]["cross_cycle"]["cr_mm"]
    );
}

/// `--no-refine`: the swarm's answers as they are (the result says so; no phase refined,
/// and each phase's fitness is its swarm's), different from the refined ones.
#[test]
fn no_refine_reports_the_swarm_as_it_is() {
    let d = scratch("no-refine");
    let data = d.join("ds");
    ok(&sonocal(&[
        "simulate",
        p(&data),
        "--cycles",
        "2",
        "--seed",
        "3",
    ]));
    let run = |extra: &[&str], name: &str| {
        let out = d.join(name);
        let mut args = vec!["calibrate", p(&data), "--backend", "cpu", "--json", p(&out)];
        args.extend_from_slice(extra);
        ok(&sonocal(&args));
        json(&out)
    };
    let raw = run(&["--no-refine"], "raw.json");
    let refined = run(&[], "refined.json");
    validate(&raw);
    assert_eq!(raw["refine"], false);
    assert_eq!(refined["refine"], true);
    let phases = raw["phases"].as_array().expect("phases");
    for ph in phases {
        assert_eq!(ph["refine_iterations"], 0, "{ph}");
    }
    let refined_any = refined["phases"]
        .as_array()
        .expect("phases")
        .iter()
        .any(|ph| ph["refine_iterations"].as_u64().unwrap_or(0) > 0);
    assert!(refined_any, "the default refines");
    assert_ne!(raw["phases"][0]["params"], refined["phases"][0]["params"]);
}

/// `convert --uncompressed` writes the pixels raw (`CompressedData = False`, one byte a
/// pixel), the default compresses them, and both read back to the same frames.
#[test]
fn convert_uncompressed_stores_raw_pixels() {
    let d = scratch("uncompressed");
    let data = d.join("ds");
    common::simulated(&data);
    let raw = d.join("raw.mha");
    let packed = d.join("packed.mha");
    ok(&sonocal(&["convert", p(&data), p(&raw), "--uncompressed"]));
    ok(&sonocal(&["convert", p(&data), p(&packed)]));
    let header = |path: &std::path::Path| {
        let bytes = std::fs::read(path).expect("mha");
        let end = bytes
            .windows(16)
            .position(|w| w == b"ElementDataFile ")
            .expect("header end");
        (
            String::from_utf8_lossy(&bytes[..end]).into_owned(),
            bytes.len(),
        )
    };
    let (h_raw, n_raw) = header(&raw);
    let (h_packed, n_packed) = header(&packed);
    assert!(h_raw.contains("CompressedData = False"), "{h_raw}");
    assert!(h_packed.contains("CompressedData = True"), "{h_packed}");
    let meta = json(&data.join("dataset.json"));
    let pixels = 180
        * meta["image"]["width"].as_u64().expect("w") as usize
        * meta["image"]["height"].as_u64().expect("h") as usize;
    assert!(n_raw >= pixels && n_raw < pixels + h_raw.len() + 4096);
    assert!(n_packed < n_raw, "{n_packed} vs {n_raw}");
    let (a, b) = (d.join("a"), d.join("b"));
    ok(&sonocal(&["convert", p(&raw), p(&a)]));
    ok(&sonocal(&["convert", p(&packed), p(&b)]));
    for f in ["s1_00000.png", "s2_00089.png"] {
        assert_eq!(
            std::fs::read(a.join("frames").join(f)).expect("a"),
            std::fs::read(b.join("frames").join(f)).expect("b"),
            "{f}"
        );
    }
}

/// `watch` prints each phase the engine publishes, and its cycle's CR/TRE, while
/// `acquire --simulate` plays the built-in phantom into `serve`.
#[test]
fn watch_prints_what_serve_publishes_from_a_simulated_acquisition() {
    let d = scratch("watch");
    let meta = d.join("meta");
    // The phantom acquire --simulate plays: the default rig (its geometry is serve's).
    ok(&sonocal(&["simulate", p(&meta), "--cycles", "1"]));
    let service = format!("sonocal-watch-{}", std::process::id());
    let dog = Watchdog::new(Duration::from_secs(120));
    let (mut serve, log) = start_serve(&dog, &meta, &service, &["--cycles", "1"]);
    let mut watch = dog.spawn(
        bin()
            .args(["watch", "--service", &service, "--phases", "90"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    );
    let mut lines = BufReader::new(watch.stdout.take().expect("stdout")).lines();
    let head = lines.next().expect("a header").expect("text");
    assert!(head.contains("cycle phase"), "{head}");
    let acquire = dog.spawn(
        bin()
            .args([
                "acquire",
                "--simulate",
                "--cycles",
                "1",
                "--rate",
                "4",
                "--service",
                &service,
            ])
            .stderr(Stdio::piped()),
    );
    let rest: Vec<String> = lines.map_while(Result::ok).collect();
    let status = watch.wait().expect("watch");
    assert!(status.success(), "{rest:?}");
    let o = acquire.wait_with_output().expect("acquire");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        serve.wait().expect("serve").success(),
        "{}",
        log.join().expect("log")
    );
    let phase_lines: Vec<&String> = rest
        .iter()
        .filter(|l| l.split_whitespace().next().is_some_and(|w| w == "0"))
        .collect();
    assert_eq!(phase_lines.len(), 90, "{rest:#?}");
    for (k, l) in phase_lines.iter().enumerate() {
        let cols: Vec<&str> = l.split_whitespace().collect();
        assert_eq!(cols[1], k.to_string(), "{l}");
        let theta: f64 = cols[2].parse().expect("θ");
        assert!(theta.is_finite() && theta.abs() < 30.0, "{l}");
    }
}

/// A detector that misses the balls says so beside its figures (issue #11: ORB on ideal
/// data printed its errors beside a 0.3 % recall with no word), and `detect` on a dataset
/// says what it finds (PLUS's dots, not balls: it reported 373 dots for 1 440 balls).
#[test]
fn low_recall_and_dots_are_explained() {
    let d = scratch("explained");
    let data = d.join("ds");
    common::simulated_with(&data, &["--cycles", "2"]);
    // The paper's ORB finds almost none of the balls: said, and the verdict fails (exit 3).
    let o = sonocal(&[
        "calibrate",
        p(&data),
        "--detector",
        "orb",
        "--backend",
        "cpu",
    ]);
    assert_eq!(
        o.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let out = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    assert!(
        out.contains("warning: the orb detector found only") && out.contains("verdict: fail"),
        "{out}"
    );
    let markers = ok(&sonocal(&["calibrate", p(&data), "--backend", "cpu"]));
    assert!(!markers.contains("found only"), "{markers}");
    let det = ok(&sonocal(&[
        "detect",
        p(&data),
        "--json",
        p(&d.join("dots.json")),
    ]));
    assert!(det.contains("not a ball's echo"), "{det}");
}
