//! `sonocal igtl-replay` read by a client built of pyigtl's message classes (an independent
//! decoder, tests/python/igtl_client.py): every frame an IMAGE with the dataset's size,
//! spacing and pixels, every tracker sample a TRANSFORM equal to its pose, the CRCs right,
//! in header versions 2 (with the sequence and frame as metadata) and 1.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::io::{BufRead, BufReader};
use std::process::Stdio;
use std::time::Duration;

use common::live::{bin, Watchdog};
use common::{p, scratch};

fn replay_and_decode(version: &str) {
    let Some(py) = common::python("igtl-replay interop test") else {
        return;
    };
    let d = scratch(&format!("igtl-replay-v{version}"));
    let data = d.join("ds");
    common::simulated(&data);
    let ds = sonocal::io::dataset::read_dataset(&data).expect("dataset");
    let dog = Watchdog::new(Duration::from_secs(120));
    let mut replay = dog.spawn(
        bin()
            .args([
                "igtl-replay",
                p(&data),
                "--listen",
                "127.0.0.1:0",
                "--rate",
                "max",
            ])
            .args(["--header-version", version])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    );
    let mut err = BufReader::new(replay.stderr.take().expect("stderr"));
    let port = loop {
        let mut line = String::new();
        assert!(err.read_line(&mut line).expect("read") > 0, "replay ended");
        if let Some(a) = line.trim().strip_prefix("igtl-replay: listening on ") {
            break a.rsplit(':').next().expect("port").to_string();
        }
    };
    let out = d.join("decoded.json");
    let o = std::process::Command::new(&py)
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/python/igtl_client.py"
        ))
        .args(["127.0.0.1", &port, p(&out)])
        .output()
        .expect("python client");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(replay.wait().expect("replay").success());
    let msgs: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let images: Vec<&serde_json::Value> = msgs.iter().filter(|m| m["type"] == "IMAGE").collect();
    let transforms: Vec<&serde_json::Value> =
        msgs.iter().filter(|m| m["type"] == "TRANSFORM").collect();
    assert_eq!(images.len(), ds.frames.len());
    assert_eq!(transforms.len(), ds.poses[0].len() + ds.poses[1].len());
    assert!(msgs.iter().all(|m| m["crc_ok"] == true), "a CRC differs");
    assert!(msgs
        .iter()
        .all(|m| m["version"].as_u64() == version.parse().ok()));
    let g = &ds.meta.image;
    for (m, f) in images.iter().zip(&ds.frames) {
        assert_eq!(m["device"], "Image_Reference");
        // pyigtl's axes are (k, j, i).
        assert_eq!(m["shape"], serde_json::json!([1, g.height, g.width]), "{m}");
        let sp = m["spacing"].as_array().unwrap();
        for (s, k) in sp.iter().zip(g.mm_per_px) {
            assert!((s.as_f64().unwrap() - k).abs() < 1e-6, "{m}");
        }
        for o in m["origin"].as_array().unwrap() {
            assert!(
                o.as_f64().unwrap().abs() < 1e-4,
                "pixel (0, 0) at the origin: {m}"
            );
        }
        let img = sonocal::io::dataset::load_frame(&ds, f).unwrap();
        let sum: u64 = img.data.iter().map(|&v| v as u64).sum();
        assert_eq!(m["pixels_sum"].as_u64(), Some(sum), "frame {}", f.frame);
        assert!((m["timestamp"].as_f64().unwrap() - f.timestamp_s).abs() < 1e-6);
        if version == "2" {
            assert_eq!(m["metadata"]["SonocalSequence"], f.sequence.to_string());
            assert_eq!(m["metadata"]["SonocalFrame"], f.frame.to_string());
        }
    }
    // Sent sequence by sequence, each in time order: the dataset's own order.
    for (m, s) in transforms.iter().zip(ds.poses.iter().flatten()) {
        let want = s.pose.matrix();
        let got = m["matrix"].as_array().unwrap();
        for r in 0..4 {
            for c in 0..4 {
                let v = got[r].as_array().unwrap()[c].as_f64().unwrap();
                // f32 on the wire.
                assert!(
                    (v - want[(r, c)]).abs() <= 1e-6 * want[(r, c)].abs().max(1.0) + 1e-4,
                    "{m}"
                );
            }
        }
        assert!((m["timestamp"].as_f64().unwrap() - s.timestamp_s).abs() < 1e-6);
        assert_eq!(m["device"], "ProbeToTracker");
    }
    let stdout =
        String::from_utf8_lossy(&replay.wait_with_output().expect("out").stdout).into_owned();
    assert!(
        stdout.contains(&format!("sent {} IMAGE", ds.frames.len())),
        "{stdout}"
    );
}

#[test]
fn igtl_replay_decodes_in_pyigtl_with_header_version_2() {
    replay_and_decode("2");
}

#[test]
fn igtl_replay_decodes_in_pyigtl_with_header_version_1() {
    replay_and_decode("1");
}
