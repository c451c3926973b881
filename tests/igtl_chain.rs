//! The OpenIGTLink chain with pyigtl at both ends (an independent implementation):
//! pyigtl's own server streams a simulated dataset at 30 Hz (tests/python/igtl_server.py)
//! → `sonocal igtl-acquire` → `sonocal serve --igtl-listen` → a client of pyigtl's message
//! classes (tests/python/igtl_client.py) receives every solved phase's transforms, and they
//! are `calibrate`'s per-phase results. Then a server that crashes mid-stream and comes back:
//! `igtl-acquire` reconnects, `serve` goes on and counts the frames lost meanwhile.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStderr, ChildStdout, Command, Stdio};
use std::time::Duration;

use common::live::{bin, calibrate_offline, serve_log, start_serve_head, Watchdog};
use common::{p, scratch};
use sonocal::dataset::Dataset;
use sonocal::geometry::Pose;

/// A simulated two-cycle dataset whose tracker samples are what an OpenIGTLink TRANSFORM
/// carries (float32: each pose is the rigid motion nearest its rounded matrix, as
/// `igtl-acquire` reads it), and the stream for the pyigtl server: `wire.json` (every
/// message in time order) and `frames.raw` (the pixels).
fn wire_dataset(dir: &Path, seed: &str) -> (PathBuf, Dataset) {
    let data = dir.join("ds");
    common::simulated_with(
        &data,
        &["--cycles", "2", "--fidelity", "realistic", "--seed", seed],
    );
    let mut ds = sonocal::io::dataset::read_dataset(&data).expect("dataset");
    let mut events: Vec<(f64, serde_json::Value)> = Vec::new();
    for (s, list) in ds.poses.iter_mut().enumerate() {
        for sample in list.iter_mut() {
            let m = sample.pose.matrix();
            let rows: [[f64; 4]; 4] =
                std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)] as f32 as f64));
            let (q, t) = sonocal::stream::pose_of(&rows).expect("rigid");
            sample.ndi_quaternion = q;
            sample.pose = Pose::from_ndi(q, t);
            events.push((
                sample.timestamp_s,
                serde_json::json!({"type": "TRANSFORM", "t": sample.timestamp_s,
                    "sequence": s + 1, "matrix": rows}),
            ));
        }
    }
    sonocal::io::dataset::write_tables(&data, &ds).expect("poses as the wire carries them");
    let mut raw = Vec::new();
    for (i, f) in ds.frames.iter().enumerate() {
        raw.extend_from_slice(
            &sonocal::io::dataset::load_frame(&ds, f)
                .expect("frame")
                .data,
        );
        events.push((
            f.timestamp_s,
            serde_json::json!({"type": "IMAGE", "t": f.timestamp_s, "sequence": f.sequence,
                "frame": f.frame, "index": i}),
        ));
    }
    events.sort_by(|a, b| a.0.total_cmp(&b.0));
    let g = &ds.meta.image;
    let wire = serde_json::json!({"width": g.width, "height": g.height, "spacing": g.mm_per_px,
        "events": events.into_iter().map(|e| e.1).collect::<Vec<_>>()});
    std::fs::write(dir.join("wire.json"), wire.to_string()).expect("wire.json");
    std::fs::write(dir.join("frames.raw"), raw).expect("frames.raw");
    (data, ds)
}

/// Reads lines of `out` until one starts with `prefix`; returns the rest of that line.
fn line_after(out: &mut BufReader<ChildStdout>, prefix: &str) -> String {
    loop {
        let mut line = String::new();
        assert!(
            out.read_line(&mut line).expect("read") > 0,
            "ended before {prefix:?}"
        );
        if let Some(rest) = line.trim().strip_prefix(prefix) {
            return rest.to_string();
        }
    }
}

fn script(name: &str) -> String {
    format!("{}/tests/python/{name}", env!("CARGO_MANIFEST_DIR"))
}

/// pyigtl's server on the dataset's stream; returns it and its port.
fn pyigtl_server(
    dog: &Watchdog,
    py: &str,
    dir: &Path,
    args: &[&str],
) -> (Child, BufReader<ChildStdout>, String) {
    let mut c = dog.spawn(
        Command::new(py)
            .arg(script("igtl_server.py"))
            .args([p(&dir.join("wire.json")), p(&dir.join("frames.raw"))])
            .args(args)
            .stdout(Stdio::piped()),
    );
    let mut out = BufReader::new(c.stdout.take().expect("stdout"));
    let port = line_after(&mut out, "igtl-server: listening on ");
    (c, out, port)
}

fn igtl_acquire(dog: &Watchdog, data: &Path, port: &str, service: &str) -> Child {
    dog.spawn(
        bin()
            .args([
                "igtl-acquire",
                p(data),
                "--connect",
                &format!("127.0.0.1:{port}"),
            ])
            .args(["--service", service])
            .stderr(Stdio::piped()),
    )
}

/// Asks `c` to end (SIGTERM) and returns what it said on stderr.
fn stop(mut c: Child) -> String {
    sonocal_ipc::terminate(c.id());
    let mut err = String::new();
    let mut e: ChildStderr = c.stderr.take().expect("stderr");
    std::io::Read::read_to_string(&mut e, &mut err).expect("stderr");
    assert!(c.wait().expect("wait").success(), "{err}");
    err
}

fn igtl_port(head: &str) -> String {
    head.lines()
        .find_map(|l| l.strip_prefix("serve: OpenIGTLink results on "))
        .and_then(|a| a.rsplit(':').next())
        .unwrap_or_else(|| panic!("no OpenIGTLink address in:\n{head}"))
        .to_string()
}

#[test]
fn pyigtl_server_to_igtl_acquire_to_serve_to_pyigtl_client_gives_calibrates_results() {
    let Some(py) = common::python("OpenIGTLink chain test") else {
        return;
    };
    let d = scratch("igtl-chain");
    let (data, ds) = wire_dataset(&d, "7");
    let offline = d.join("offline.json");
    calibrate_offline(&data, &offline, &[]);

    let dog = Watchdog::new(Duration::from_secs(150));
    let service = format!("sonocal-test-igtl-{}", std::process::id());
    let (serve, log, head) = start_serve_head(
        &dog,
        &data,
        &service,
        &["--cycles", "2", "--estimate", "none", "--igtl-listen", "0"],
    );
    let results = d.join("results.json");
    let mut client = dog.spawn(
        Command::new(&py)
            .arg(script("igtl_client.py"))
            .args(["127.0.0.1", &igtl_port(&head), p(&results)])
            .stdout(Stdio::piped()),
    );
    let mut client_out = BufReader::new(client.stdout.take().expect("stdout"));
    line_after(&mut client_out, "igtl-client: connected");
    let (mut server, mut server_out, port) = pyigtl_server(&dog, &py, &d, &[]);
    let acquire = igtl_acquire(&dog, &data, &port, &service);

    let log = serve_log(serve, log);
    assert!(client.wait().expect("client").success());
    let sent = line_after(&mut server_out, "igtl-server: sent ");
    assert!(server.wait().expect("server").success());
    let acq = stop(acquire);

    // Nothing lost on the way: every frame published, received, none dropped or refused.
    let n_frames = ds.frames.len();
    let n_poses = ds.poses[0].len() + ds.poses[1].len();
    assert_eq!(sent, (n_frames + n_poses).to_string());
    assert!(
        acq.contains(&format!(
            "{n_frames} frames and {n_poses} tracker samples published"
        )),
        "{acq}"
    );
    assert!(acq.contains("0 CRC failures, 0 malformed, 0 of unknown types, 0 ignored, 0 images and 0 poses refused, 0 backwards, 0 wild, 0 frames missing"), "{acq}");
    assert!(log.contains(&format!("serve: {n_frames} frames,")), "{log}");
    assert!(
        log.contains("0 dropped, 0 tracker samples dropped, 0 rejected"),
        "{log}"
    );

    // Every solved phase's two transforms, as calibrate gives them (float32 on the wire).
    let off: serde_json::Value = common::json(&offline);
    let msgs: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&results).unwrap()).unwrap();
    assert!(msgs
        .iter()
        .all(|m| m["crc_ok"] == true && m["version"] == 2));
    let transforms: Vec<&serde_json::Value> =
        msgs.iter().filter(|m| m["type"] == "TRANSFORM").collect();
    let phases = off["phases"].as_array().unwrap();
    let solved: Vec<&serde_json::Value> = phases.iter().filter(|ph| ph["solved"] == true).collect();
    assert_eq!(phases.len(), 180);
    assert!(
        solved.len() >= 170,
        "{} phases solved offline",
        solved.len()
    );
    assert_eq!(transforms.len(), 2 * solved.len());
    let mut worst = 0.0f64;
    for ph in &solved {
        for curve in ["1", "2"] {
            let m = transforms
                .iter()
                .find(|m| {
                    m["device"] == format!("ImageToBreast_C{curve}")
                        && m["metadata"]["SonocalCycle"].as_str() == Some(&ph["cycle"].to_string())
                        && m["metadata"]["SonocalPhase"].as_str() == Some(&ph["phase"].to_string())
                })
                .unwrap_or_else(|| panic!("no transform for {} curve {curve}", ph["phase"]));
            let want = ph["image_to_breast"][curve].as_array().unwrap();
            for r in 0..4 {
                for c in 0..4 {
                    let got = m["matrix"][r][c].as_f64().unwrap();
                    let w = want[r * 4 + c].as_f64().unwrap();
                    let rel = (got - w).abs() / w.abs().max(f64::MIN_POSITIVE);
                    if w != 0.0 || got != 0.0 {
                        worst = worst.max(rel);
                    }
                }
            }
        }
    }
    eprintln!("worst relative difference from calibrate: {worst:.2e}");
    assert!(worst <= 1e-6, "{worst:e}");
    // Each cycle's evaluation as a STRING holding its numbers.
    let cycles: Vec<serde_json::Value> = msgs
        .iter()
        .filter(|m| m["type"] == "STRING" && m["device"] == "SonocalCycle")
        .map(|m| serde_json::from_str(m["string"].as_str().unwrap()).unwrap())
        .collect();
    assert_eq!(cycles.len(), 2);
    let cross = &off["evaluation"]["cross_cycle"];
    let got = cycles[1]["cross_cycle"]["tre_mm"].as_f64().unwrap();
    assert!(
        (got - cross["tre_mm"].as_f64().unwrap()).abs() < 1e-12,
        "{got} vs {cross}"
    );
}

/// The server crashes mid-stream and a new one comes back on the same port, the messages
/// between lost: `igtl-acquire` reconnects, `serve` counts the lost frames and calibrates
/// both cycles' remaining phases.
#[test]
fn a_crashed_server_is_reconnected_and_the_gap_counted() {
    let Some(py) = common::python("OpenIGTLink reconnection test") else {
        return;
    };
    let d = scratch("igtl-crash");
    let (data, _) = wire_dataset(&d, "8");
    let wire: serde_json::Value = common::json(&d.join("wire.json"));
    let events = wire["events"].as_array().unwrap();
    let (crash, resume) = (150usize, 210usize);
    let lost = events[crash..resume]
        .iter()
        .filter(|e| e["type"] == "IMAGE")
        .count();
    assert!(lost > 0);

    let dog = Watchdog::new(Duration::from_secs(150));
    let service = format!("sonocal-test-igtl-crash-{}", std::process::id());
    let json = d.join("live.json");
    let (serve, log, _) = start_serve_head(
        &dog,
        &data,
        &service,
        &[
            "--cycles",
            "2",
            "--idle-exit",
            "10",
            "--estimate",
            "none",
            "--json",
            p(&json),
        ],
    );
    let crash_s = crash.to_string();
    // (Their stdout kept open: a closed pipe would end them before they crash or finish.)
    let (mut first, _first_out, port) =
        pyigtl_server(&dog, &py, &d, &["--speed", "2", "--crash-after", &crash_s]);
    let acquire = igtl_acquire(&dog, &data, &port, &service);
    assert_eq!(first.wait().expect("first server").code(), Some(3));
    let resume_s = resume.to_string();
    let (mut second, _second_out, _) = pyigtl_server(
        &dog,
        &py,
        &d,
        &["--speed", "2", "--port", &port, "--from", &resume_s],
    );
    let log = serve_log(serve, log);
    assert!(second.wait().expect("second server").success());
    let acq = stop(acquire);
    // Two at least: a reconnection can land in the crashing server's backlog and be reset.
    let connections: u64 = acq
        .split([';', ','])
        .find_map(|p| p.trim().strip_suffix(" connections"))
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no connection count in {acq}"));
    assert!(connections >= 2, "{acq}");
    assert!(acq.contains(&format!("{lost} frames missing")), "{acq}");
    assert!(log.contains(&format!("; {lost} dropped,")), "{log}");
    let v = common::json(&json);
    let solved = v["phases"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|ph| ph["solved"] == true && ph["cycle"] == 1)
        .count();
    assert!(
        solved >= 85,
        "cycle 1: {solved} phases solved after the reconnection\n{log}"
    );
}
