//! The live processes and signals: SIGTERM and SIGINT end `serve` and `acquire` cleanly
//! (their ports removed, their summaries printed) at any moment after they say they are
//! ready; the other signals iceoryx2's handlers catch end nothing.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::process::{Command, Stdio};
use std::time::Duration;

use common::live::{acquire, bin, csv_rows, live_dataset, start_serve, summary_count, Watchdog};
use common::scratch;

/// SIGTERM ends `serve` cleanly: exit 0, its summary printed (the loop was left and its
/// ports dropped), no dead node left behind.
#[test]
fn sigterm_ends_serve_cleanly() {
    let dir = scratch("sigterm");
    let data = dir.join("dataset");
    common::simulated(&data);
    let dog = Watchdog::new(Duration::from_secs(60));
    // At once after it says it is ready (its handlers must already be installed: iceoryx2
    // installs them lazily, and a signal before that killed serve), and in its wait.
    for (k, delay) in [0u64, 0, 0, 300].into_iter().enumerate() {
        let service = format!("sonocal-test-term-{}-{k}", std::process::id());
        let (mut serve, log) = start_serve(&dog, &data, &service, &[]);
        std::thread::sleep(Duration::from_millis(delay));
        assert!(sonocal_ipc::terminate(serve.id()));
        let status = serve.wait().expect("serve");
        let log = log.join().expect("log");
        assert!(
            status.success(),
            "SIGTERM {delay} ms after ready: {status:?}\n{log}"
        );
        assert!(log.contains("serve: 0 frames"), "{log}");
    }
}

/// Signals other than SIGINT/SIGTERM that iceoryx2's handlers catch (SIGTSTP — a
/// terminal's Ctrl-Z —, SIGCONT, SIGUSR1, SIGURG) cut the processes' waits short but end
/// nothing: `serve` and both `acquire` processes go on (they once took any of them for a
/// stop), every frame and tracker sample arrives, and SIGTERM still ends serve cleanly.
#[test]
fn stray_signals_end_no_live_process() {
    let dir = scratch("stray-signals");
    let data = live_dataset(&dir, "1");
    let service = format!("sonocal-test-stray-{}", std::process::id());
    let dog = Watchdog::new(Duration::from_secs(90));
    let (mut serve, log) = start_serve(&dog, &data, &service, &["--estimate", "none"]);
    let frames = acquire(&dog, &data, "--frames", "2", &service);
    let poses = acquire(&dog, &data, "--poses", "2", &service);
    for _ in 0..5 {
        std::thread::sleep(Duration::from_millis(300));
        for pid in [serve.id(), frames.id(), poses.id()] {
            for sig in ["-TSTP", "-CONT", "-USR1", "-URG"] {
                assert!(Command::new("kill")
                    .args([sig, &pid.to_string()])
                    .status()
                    .expect("kill")
                    .success());
            }
        }
    }
    for (what, child) in [("frames", frames), ("poses", poses)] {
        let out = child.wait_with_output().expect("acquire");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "acquire {what}: {err}");
        assert!(!err.contains("interrupted"), "acquire {what}: {err}");
    }
    // The engine is still there after the acquisition has ended.
    assert!(serve.try_wait().expect("serve").is_none(), "serve ended");
    assert!(sonocal_ipc::terminate(serve.id()));
    let status = serve.wait().expect("serve");
    let log = log.join().expect("log");
    assert!(status.success(), "{log}");
    assert_eq!(
        summary_count(&log, " frames,"),
        csv_rows(&data, "frames.csv"),
        "{log}"
    );
    assert_eq!(
        summary_count(&log, " poses,"),
        csv_rows(&data, "poses.csv"),
        "{log}"
    );
    assert_eq!(summary_count(&log, " tracker samples dropped"), 0, "{log}");
}

/// `acquire` publishing both streams from one process ends both on SIGTERM (issue #11:
/// only the pose thread stopped; the frames went on to the end).
#[test]
fn sigterm_ends_both_streams_of_one_acquire() {
    let dir = scratch("acquire-term");
    let data = live_dataset(&dir, "2");
    let service = format!("sonocal-test-acqterm-{}", std::process::id());
    let dog = Watchdog::new(Duration::from_secs(60));
    let mut child = dog.spawn(
        bin()
            .arg("acquire")
            .arg(&data)
            .args(["--rate", "real", "--service", &service])
            .stderr(Stdio::piped()),
    );
    std::thread::sleep(Duration::from_millis(800));
    assert!(sonocal_ipc::terminate(child.id()));
    let status = child.wait().expect("acquire");
    let mut log = String::new();
    use std::io::Read;
    child
        .stderr
        .take()
        .expect("stderr")
        .read_to_string(&mut log)
        .expect("log");
    assert!(status.success(), "{status:?}\n{log}");
    // The recording lasts 12 s (360 frames, 2 × 360 tracker samples); both threads
    // stopped at the signal, well short of the end.
    for (st, all) in [("Frames", 360), ("Poses", 720)] {
        let line = log
            .lines()
            .find(|l| l.starts_with(&format!("acquire {st}:")))
            .unwrap_or_else(|| panic!("no {st} report:\n{log}"));
        assert!(line.ends_with("interrupted"), "{line}");
        let sent: usize = line
            .split_whitespace()
            .nth(2)
            .and_then(|n| n.parse().ok())
            .expect("count");
        assert!(sent < all / 2, "{line}");
    }
}

/// SIGINT ends `serve` and `acquire` mid-run with exit 0, and their ports are gone from the
/// services (removed by them, not left for dead-node cleanup).
#[test]
fn sigint_ends_every_process_and_removes_its_ports() {
    use sonocal_ipc::iceoryx2::prelude::PortFactory;
    use sonocal_ipc::{self as ipc};
    let dir = scratch("sigint");
    let data = live_dataset(&dir, "2");
    let service = format!("sonocal-test-int-{}", std::process::id());
    let names = ipc::Names::new(&service);
    let node = ipc::node("sonocal-test-observer").expect("node");
    let frames = ipc::frames_service(&node, &names).expect("frames");
    let dog = Watchdog::new(Duration::from_secs(90));
    let (mut serve, log) = start_serve(&dog, &data, &service, &[]);
    let publisher = acquire(&dog, &data, "--frames", "real", &service);
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(
        frames.dynamic_config().number_of_subscribers(),
        1,
        "the engine subscribes"
    );
    assert_eq!(
        frames.dynamic_config().number_of_publishers(),
        1,
        "acquisition publishes"
    );
    for pid in [publisher.id(), serve.id()] {
        assert!(Command::new("kill")
            .args(["-INT", &pid.to_string()])
            .status()
            .expect("kill")
            .success());
    }
    let p = publisher.wait_with_output().expect("acquire");
    assert!(p.status.success(), "{}", String::from_utf8_lossy(&p.stderr));
    assert!(String::from_utf8_lossy(&p.stderr).contains("interrupted"));
    let st = serve.wait().expect("serve");
    let log = log.join().expect("log");
    assert!(st.success(), "{log}");
    assert_eq!(
        frames.dynamic_config().number_of_subscribers(),
        0,
        "the engine's port is gone"
    );
    assert_eq!(
        frames.dynamic_config().number_of_publishers(),
        0,
        "acquisition's port is gone"
    );
}
