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

/// Waits up to `limit` for `child` to end; kills it and returns `None` past that.
fn wait_for(child: &mut std::process::Child, limit: Duration) -> Option<std::process::ExitStatus> {
    let until = std::time::Instant::now() + limit;
    loop {
        if let Some(s) = child.try_wait().expect("wait") {
            return Some(s);
        }
        if std::time::Instant::now() > until {
            let _ = child.kill();
            let _ = child.wait();
            return None;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The processes whose command line holds `needle`.
fn processes_with(needle: &str) -> Vec<u32> {
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    dir.flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
        .filter(|&pid| pid != std::process::id())
        .filter(|pid| {
            std::fs::read(format!("/proc/{pid}/cmdline"))
                .is_ok_and(|c| String::from_utf8_lossy(&c).contains(needle))
        })
        .collect()
}

/// A flood of rejected frames, with serve's stdout and stderr pipes that nobody reads:
/// its messages are a few a second and a count, never a write that blocks, and SIGTERM
/// still ends it at once (it printed a line per frame and, the pipe full, ignored SIGTERM
/// for over a minute).
#[test]
fn a_flood_of_rejections_with_nobody_reading_never_blocks_serve() {
    use std::io::BufRead;
    let dir = scratch("flood-log");
    let data = live_dataset(&dir, "1");
    // serve's geometry is another rig's: every 640×480 frame is refused for its size.
    let small = dir.join("small");
    std::fs::create_dir_all(&small).expect("small");
    common::tiny_dataset(&small);
    let service = format!("sonocal-test-floodlog-{}", std::process::id());
    let dog = Watchdog::new(Duration::from_secs(120));
    let mut serve = dog.spawn(
        bin()
            .arg("serve")
            .arg(&small)
            .args(["--service", &service, "--estimate", "none"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    );
    let mut err = std::io::BufReader::new(serve.stderr.take().expect("stderr"));
    let mut line = String::new();
    while !line.contains("waiting on") {
        line.clear();
        assert!(err.read_line(&mut line).expect("read") > 0, "serve ended");
    }
    // From now on nobody reads serve's pipes (both stay open).
    let _stdout = serve.stdout.take();
    let flood = dog.spawn(
        bin()
            .arg("acquire")
            .arg(&data)
            .args([
                "--frames",
                "--rate",
                "max",
                "--repeat",
                "20",
                "--service",
                &service,
            ])
            .stderr(Stdio::null()),
    );
    let out = flood.wait_with_output().expect("acquire");
    assert!(out.status.success());
    assert!(sonocal_ipc::terminate(serve.id()));
    let status = wait_for(&mut serve, Duration::from_secs(15));
    assert!(status.is_some(), "serve did not end within 15 s of SIGTERM");
    assert!(status.expect("ended").success());
    let mut rest = String::new();
    use std::io::Read;
    let _ = err.read_to_string(&mut rest);
    assert!(rest.contains("more in the last second"), "{rest}");
    let said = rest.lines().filter(|l| l.starts_with("rejected: ")).count();
    assert!(said < 500, "{said} lines of rejections");
    assert!(summary_count(&rest, " rejected") > 1000, "{rest}");
}

/// `serve --json` writes a result only when a phase was recalibrated: with no input it
/// writes nothing and says so (it wrote a result of 0 phases behind exit 0).
#[test]
fn serve_writes_no_result_without_a_phase() {
    let dir = scratch("serve-empty");
    let data = dir.join("small");
    std::fs::create_dir_all(&data).expect("small");
    common::tiny_dataset(&data);
    let out = dir.join("live.json");
    let service = format!("sonocal-test-empty-{}", std::process::id());
    let dog = Watchdog::new(Duration::from_secs(60));
    let (mut serve, log) = start_serve(
        &dog,
        &data,
        &service,
        &["--json", out.to_str().expect("utf8")],
    );
    std::thread::sleep(Duration::from_millis(300));
    assert!(sonocal_ipc::terminate(serve.id()));
    let status = serve.wait().expect("serve");
    let log = log.join().expect("log");
    assert_eq!(status.code(), Some(1), "{log}");
    assert!(
        log.contains("not written: no phase was recalibrated"),
        "{log}"
    );
    assert!(!out.exists());
}

/// Two publishers on one service, one per curve (as two `igtl-acquire`s are), each
/// numbering its own samples, the second starting a second after the first: nothing is
/// counted as dropped or restarted (their numbers were taken as one count: 209 bogus
/// restarts, thousands "dropped" while every sample arrived).
#[test]
fn two_publishers_one_per_curve_count_their_own_samples() {
    use sonocal_ipc::{self as ipc, FrameHeader, PoseMsg};
    let dir = scratch("two-publishers");
    let data = live_dataset(&dir, "1");
    let ds = sonocal::io::dataset::read_dataset(&data).expect("dataset");
    let service = format!("sonocal-test-twopub-{}", std::process::id());
    let names = ipc::Names::new(&service);
    let dog = Watchdog::new(Duration::from_secs(120));
    let (mut serve, log) = start_serve(&dog, &data, &service, &["--estimate", "none"]);
    let bytes = ds.meta.image.width as usize * ds.meta.image.height as usize;
    struct Curve {
        _node: sonocal_ipc::iceoryx2::node::Node<ipc::Svc>,
        frames: ipc::FramePublisher,
        poses: ipc::PosePublisher,
        wake: sonocal_ipc::iceoryx2::port::notifier::Notifier<ipc::Svc>,
        sample: [u64; 2],
    }
    let mut curves: Vec<Curve> = (0..2)
        .map(|k| {
            let node = ipc::node(&format!("sonocal-test-curve-{k}")).expect("node");
            let fs = ipc::frames_service(&node, &names).expect("frames");
            let ps = ipc::poses_service(&node, &names).expect("poses");
            let ws = ipc::engine_wake(&node, &names).expect("wake");
            Curve {
                frames: ipc::frame_publisher(&fs, bytes).expect("frame publisher"),
                poses: ipc::pose_publisher(&ps).expect("pose publisher"),
                wake: ipc::notifier(&ws).expect("notifier"),
                _node: node,
                sample: [0, 0],
            }
        })
        .collect();
    // Each curve's events in its time order; curve 2's published from a second after
    // curve 1's first (its own timestamps unchanged).
    enum Ev {
        Frame(usize),
        Pose(usize),
    }
    let mut events: Vec<(f64, usize, Ev)> = Vec::new();
    for s in 0..2 {
        let t0 = ds.poses[s][0].timestamp_s.min(
            ds.frames
                .iter()
                .filter(|f| f.sequence as usize == s + 1)
                .map(|f| f.timestamp_s)
                .fold(f64::INFINITY, f64::min),
        );
        let shift = s as f64 - t0;
        events.extend(
            ds.poses[s]
                .iter()
                .enumerate()
                .map(|(i, p)| (p.timestamp_s + shift, s, Ev::Pose(i))),
        );
        events.extend(
            ds.frames
                .iter()
                .enumerate()
                .filter(|(_, f)| f.sequence as usize == s + 1)
                .map(|(i, f)| (f.timestamp_s + shift, s, Ev::Frame(i))),
        );
    }
    events.sort_by(|a, b| {
        a.0.total_cmp(&b.0)
            .then((matches!(a.2, Ev::Frame(_))).cmp(&matches!(b.2, Ev::Frame(_))))
    });
    for (_, s, ev) in &events {
        let c = &mut curves[*s];
        match ev {
            Ev::Pose(i) => {
                let p = &ds.poses[*s][*i];
                let tr = p.pose.translation;
                let msg = PoseMsg {
                    sequence: *s as u32 + 1,
                    status: 0,
                    timestamp_ns: (p.timestamp_s * 1e9).round() as u64,
                    sample: c.sample[1],
                    published_ns: ipc::wall_ns(),
                    quaternion: p.ndi_quaternion,
                    translation: [tr.x, tr.y, tr.z],
                };
                c.sample[1] += 1;
                c.poses.send_copy(msg).expect("pose");
            }
            Ev::Frame(i) => {
                let f = &ds.frames[*i];
                let img = sonocal::io::dataset::load_frame(&ds, f).expect("frame");
                let mut sample = c.frames.loan_slice_uninit(img.data.len()).expect("loan");
                *sample.user_header_mut() = FrameHeader {
                    sequence: f.sequence as u32,
                    frame: f.frame,
                    width: img.width as u32,
                    height: img.height as u32,
                    timestamp_ns: (f.timestamp_s * 1e9).round() as u64,
                    sample: c.sample[0],
                    published_ns: ipc::wall_ns(),
                };
                c.sample[0] += 1;
                sample.write_from_slice(&img.data).send().expect("send");
                // Paced so that no queue overflows: nothing is really lost.
                std::thread::sleep(Duration::from_millis(8));
            }
        }
        let _ = c.wake.notify();
    }
    std::thread::sleep(Duration::from_millis(1500));
    assert!(sonocal_ipc::terminate(serve.id()));
    let status = serve.wait().expect("serve");
    let log = log.join().expect("log");
    drop(curves);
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
    assert_eq!(summary_count(&log, " dropped,"), 0, "{log}");
    assert_eq!(summary_count(&log, " tracker samples dropped"), 0, "{log}");
    assert_eq!(summary_count(&log, " publisher restarts"), 0, "{log}");
}

/// `demo --live` asked to stop (SIGTERM) stops everything it started, writes nothing
/// and says it was interrupted (exit 1; it said "0/0 phases solved" behind exit 0 and
/// wrote a result of 0 phases); killed outright (SIGKILL), its acquisition processes end
/// with it, and the temporary data it left is swept by the next demo.
#[test]
fn demo_live_stops_cleanly_and_its_children_die_with_it() {
    let dir = scratch("demo-live-stop");
    let dog = Watchdog::new(Duration::from_secs(150));
    for kill in [false, true] {
        let out = dir.join(if kill { "killed" } else { "termed" });
        let mut demo = dog.spawn(
            bin()
                .args(["demo", "--live", "--out", out.to_str().expect("utf8")])
                .stdout(Stdio::null())
                .stderr(Stdio::piped()),
        );
        let service = format!("sonocal-demo-{}", demo.id());
        // Until its acquisition processes run.
        let until = std::time::Instant::now() + Duration::from_secs(60);
        while processes_with(&service).is_empty() {
            assert!(std::time::Instant::now() < until, "no acquisition started");
            std::thread::sleep(Duration::from_millis(100));
        }
        std::thread::sleep(Duration::from_millis(1500));
        let data = std::env::temp_dir().join(format!("sonocal-demo-live-{}", demo.id()));
        if kill {
            let _ = demo.kill();
            let _ = demo.wait();
            let until = std::time::Instant::now() + Duration::from_secs(10);
            while !processes_with(&service).is_empty() {
                assert!(
                    std::time::Instant::now() < until,
                    "acquisition outlived the demo"
                );
                std::thread::sleep(Duration::from_millis(100));
            }
            assert!(data.exists(), "the killed demo's data");
            // The next demo sweeps it (stopped at once: the sweep is its first step).
            let mut next = dog.spawn(
                bin()
                    .args(["demo", "--out", dir.join("next").to_str().expect("utf8")])
                    .stdout(Stdio::null())
                    .stderr(Stdio::null()),
            );
            let until = std::time::Instant::now() + Duration::from_secs(30);
            while data.exists() {
                assert!(std::time::Instant::now() < until, "not swept");
                std::thread::sleep(Duration::from_millis(100));
            }
            // Stopped (SIGTERM) in its simulation: exit 1, and nothing of it left in the
            // temporary folder (it left 11–80 MB there each time).
            assert!(sonocal_ipc::terminate(next.id()));
            let pid = next.id();
            let status = wait_for(&mut next, Duration::from_secs(60)).expect("the demo ends");
            assert_eq!(status.code(), Some(1));
            let left: Vec<String> = std::fs::read_dir(std::env::temp_dir())
                .expect("tmp")
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.contains(&format!("sonocal-demo-{pid}")))
                .collect();
            assert!(left.is_empty(), "{left:?}");
            // What the killed engine left in shared memory is removed.
            sonocal_ipc::cleanup_dead_nodes();
        } else {
            assert!(sonocal_ipc::terminate(demo.id()));
            let status = wait_for(&mut demo, Duration::from_secs(30)).expect("the demo ends");
            let mut err = String::new();
            use std::io::Read;
            let _ = demo.stderr.take().expect("stderr").read_to_string(&mut err);
            assert_eq!(status.code(), Some(1), "{err}");
            assert!(err.contains("interrupted"), "{err}");
            assert!(!out.join("result_live.json").exists());
            assert!(
                processes_with(&service).is_empty(),
                "acquisition left running"
            );
            assert!(!data.exists(), "temporary data left");
        }
    }
}
