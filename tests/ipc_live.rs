//! The live stack as real processes over iceoryx2: `serve`, and `acquire --frames` and
//! `acquire --poses` as separate processes, on a unique service name, under a watchdog.
//! Replaying a dataset through it gives `calibrate`'s per-phase results.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use common::live::{
    acquire, bin, calibrate_offline, csv_rows, live_dataset, serve_log, start_serve, summary_count,
    Watchdog,
};
use common::scratch;

/// The real-time replays and the live demo, one at a time: side by side on two cores (the
/// GPU one compiling lavapipe's shaders at its start) each starved the other's engine for
/// over a second and its queues overflowed.
fn heavy() -> std::sync::MutexGuard<'static, ()> {
    static HEAVY: std::sync::Mutex<()> = std::sync::Mutex::new(());
    HEAVY.lock().unwrap_or_else(|e| e.into_inner())
}

fn phases(path: &Path) -> (Vec<serde_json::Value>, serde_json::Value) {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).expect("result")).expect("json");
    (
        v["phases"].as_array().expect("phases").clone(),
        v["evaluation"]["cross_cycle"].clone(),
    )
}

#[test]
fn replay_through_the_live_stack_gives_the_offline_answers() {
    // 2× real time: the engine's frame queue then holds 2 s of frames, room for the suite's
    // load on two cores. (At 4× it once lost a run of tracker samples ending at 2.294 s
    // each time: the newest 256 of sequence 1's, kept by a queue that serve did not read
    // while it drained frames — fixed; `a_flood_of_frames_never_starves_the_tracker`.)
    replay_through_the_live_stack("cpu", "2");
}

/// `serve --backend gpu`: each frame detected and each phase's swarm run on the GPU as it
/// arrives gives `calibrate --backend gpu`'s answers (at half real time: lavapipe, a CPU
/// renderer, kept up with real time on a 2-vCPU Intel Xeon but not on a 2.45 GHz AMD EPYC,
/// where the engine fell behind, its tracker queue overflowed and frames lost their poses —
/// the commit before this one fails the same way there).
#[test]
fn replay_through_the_live_stack_on_the_gpu_gives_the_offline_gpu_answers() {
    if common::gpu().is_none() {
        return;
    }
    replay_through_the_live_stack("gpu", "0.5");
}

/// Replays a simulated two-cycle dataset through acquire ×2 + serve on `backend` at
/// `rate` × real time and compares every phase with `calibrate` on the same backend,
/// both without shared-parameter estimation (live, a cycle's phases use the estimates
/// refreshed from the cycles before it; offline, every phase uses the whole recording's:
/// `tests/live.rs` checks the live estimates).
fn replay_through_the_live_stack(backend: &str, rate: &str) {
    let _one_at_a_time = heavy();
    let dir = scratch(&format!("replay-{backend}"));
    let data = dir.join("dataset");
    let st = bin()
        .args([
            "simulate",
            data.to_str().unwrap(),
            "--cycles",
            "2",
            "--seed",
            "7",
        ])
        .output()
        .expect("simulate");
    assert!(st.status.success());
    let offline = dir.join("offline.json");
    calibrate_offline(&data, &offline, &["--backend", backend]);

    let service = format!("sonocal-test-{backend}-{}", std::process::id());
    let live = dir.join("live.json");
    let dog = Watchdog::new(Duration::from_secs(120));
    // Returns once the engine's subscribers exist (samples sent before are not kept).
    let (serve, log) = start_serve(
        &dog,
        &data,
        &service,
        &[
            "--cycles",
            "2",
            "--backend",
            backend,
            "--estimate",
            "none",
            "--json",
            live.to_str().unwrap(),
        ],
    );
    let acquire = |what: &str| acquire(&dog, &data, what, rate, &service);
    let mut frames = acquire("--frames");
    let mut poses = acquire("--poses");
    assert!(frames.wait().expect("frames").success());
    assert!(poses.wait().expect("poses").success());
    let log = serve_log(serve, log);
    assert!(
        log.contains("0 dropped, 0 tracker samples dropped, 0 rejected"),
        "{log}"
    );

    let (a, ca) = phases(&live);
    let (b, cb) = phases(&offline);
    assert_eq!(a.len(), 180);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x, y, "live and offline phase differ");
    }
    assert_eq!(ca["cr_mm"], cb["cr_mm"]);
    assert_eq!(ca["tre_mm"], cb["tre_mm"]);
    let stages = |p: &Path| -> serde_json::Value {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(p).expect("result")).expect("json");
        v["backend_stages"].clone()
    };
    let want: &[&str] = if backend == "gpu" {
        &["markers", "swarm"]
    } else {
        &[]
    };
    assert_eq!(stages(&live), serde_json::json!(want), "{log}");
    assert_eq!(stages(&live), stages(&offline));
}

/// `sonocal demo --live`: one command starts the acquisition processes and the engine,
/// runs two cycles in real time, prints the tables, and leaves nothing running.
#[test]
fn demo_live_runs_two_cycles_and_stops_everything() {
    let _one_at_a_time = heavy();
    let dir = scratch("demo");
    let dog = Watchdog::new(Duration::from_secs(180));
    let child = dog.spawn(
        bin()
            .args(["demo", "--live", "--out", dir.to_str().unwrap()])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    );
    let pid = child.id();
    let o = child.wait_with_output().expect("demo --live");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for needle in [
        "published cycle 1: 90 phases solved",
        "0 frames dropped",
        "Table 3",
        "Table 4",
        "live over iceoryx2",
    ] {
        assert!(stdout.contains(needle), "{needle} missing from:\n{stdout}");
    }
    let v: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("result_live.json")).expect("result_live.json"),
    )
    .expect("json");
    assert_eq!(v["phases"].as_array().expect("phases").len(), 180);
    assert!(v["truth"]["recall"].as_f64().expect("recall") > 0.99);
    // No acquisition process of this demo survives it.
    let ps = Command::new("ps")
        .args(["-eo", "ppid,args"])
        .output()
        .expect("ps");
    let left: Vec<String> = String::from_utf8_lossy(&ps.stdout)
        .lines()
        .filter(|l| l.contains(&format!("sonocal-demo-{pid}")))
        .map(str::to_string)
        .collect();
    assert!(left.is_empty(), "still running: {left:?}");
}

/// Samples that lie (a header that disagrees with its payload, impossible dimensions, an
/// unknown sequence, a NaN pose, time going backwards, a tracker error) are rejected and
/// counted over the wire, and the engine then calibrates a whole cycle as usual.
#[test]
fn malformed_samples_are_rejected_and_the_engine_keeps_running() {
    use sonocal_ipc::{self as ipc, FrameHeader, PoseMsg};
    let dir = scratch("malformed");
    let data = dir.join("dataset");
    assert!(bin()
        .args([
            "simulate",
            data.to_str().unwrap(),
            "--cycles",
            "1",
            "--fidelity",
            "ideal",
            "--seed",
            "3"
        ])
        .output()
        .expect("simulate")
        .status
        .success());
    let service = format!("sonocal-test-bad-{}", std::process::id());
    let out = dir.join("live.json");
    let dog = Watchdog::new(Duration::from_secs(120));
    let (mut serve, log) = start_serve(
        &dog,
        &data,
        &service,
        &["--idle-exit", "2", "--json", out.to_str().unwrap()],
    );

    let names = ipc::Names::new(&service);
    let node = ipc::node("sonocal-test-liar").expect("node");
    let frames = ipc::frames_service(&node, &names).expect("frames");
    let poses = ipc::poses_service(&node, &names).expect("poses");
    let wake = ipc::notifier(&ipc::engine_wake(&node, &names).expect("wake")).expect("notifier");
    let fp = ipc::frame_publisher(&frames, 640 * 480).expect("frame publisher");
    let pp = ipc::pose_publisher(&poses).expect("pose publisher");
    let send_frame = |sequence: u32, width: u32, height: u32, bytes: usize, sample: u64| {
        let s = fp.loan_slice_uninit(bytes).expect("loan");
        let mut s = s.write_from_fn(|_| 0u8);
        *s.user_header_mut() = FrameHeader {
            sequence,
            frame: 0,
            width,
            height,
            timestamp_ns: 1_000_000_000,
            sample,
            published_ns: ipc::wall_ns(),
        };
        s.send().expect("send");
        wake.notify().expect("notify");
    };
    send_frame(1, 640, 480, 100, 0); // header disagrees with the payload
    send_frame(1, 100_000, 1, 100_000, 1); // impossible for this dataset
    send_frame(7, 640, 480, 640 * 480, 2); // unknown sequence
    let pose = |timestamp_ns: u64, q: [f64; 4], status: u32, sample: u64| PoseMsg {
        sequence: 1,
        status,
        timestamp_ns,
        sample,
        published_ns: ipc::wall_ns(),
        quaternion: q,
        translation: [0.0; 3],
    };
    pp.send_copy(pose(5_000_000_000, [f64::NAN, 0.0, 0.0, 0.0], 0, 0))
        .expect("send"); // NaN
    pp.send_copy(pose(1, [1.0, 0.0, 0.0, 0.0], 0, 1))
        .expect("send"); // accepted (t = 1 ns) once the next follows it
    pp.send_copy(pose(2, [1.0, 0.0, 0.0, 0.0], 0, 2))
        .expect("send"); // accepted (t = 2 ns)
    pp.send_copy(pose(0, [1.0, 0.0, 0.0, 0.0], 0, 3))
        .expect("send"); // backwards
    pp.send_copy(pose(3, [1.0, 0.0, 0.0, 0.0], 3, 4))
        .expect("send"); // tracker error
    wake.notify().expect("notify");

    // Then the dataset as usual (a sample of sequence 1 at t = 0, before the accepted 2 ns
    // one, is refused as going backwards; the rest goes through).
    let ds = sonocal::io::dataset::read_dataset(&data).expect("dataset");
    std::thread::scope(|sc| {
        for st in [
            sonocal::stream::Stream::Poses,
            sonocal::stream::Stream::Frames,
        ] {
            let (ds, names) = (&ds, &names);
            sc.spawn(move || {
                sonocal::stream::acquire(ds, names, st, sonocal::stream::Rate::Real(4.0), 1)
                    .expect("acquire")
            });
        }
    });
    let status = serve.wait().expect("serve");
    // The liar's samples live in its publishers' memory: they go only now.
    drop((fp, pp, wake, frames, poses, node));
    let log = log.join().expect("log");
    assert!(status.success(), "{log}");
    for needle in [
        "payload has 100 bytes",
        "100000×1 frame",
        "unknown sequence 7",
        "quaternion norm",
        "is before the previous",
        "tracker status 3",
    ] {
        assert!(log.contains(needle), "{needle} not reported:\n{log}");
    }
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).expect("live.json")).expect("json");
    assert!(
        v["live"]["rejected"].as_u64().expect("rejected") >= 6,
        "{}",
        v["live"]
    );
    assert!(
        !v["phases"].as_array().expect("phases").is_empty(),
        "the engine went on recalibrating"
    );
}

/// A second engine on a service name already served refuses, naming it (issue #11:
/// both ran and every phase was published twice).
#[test]
fn a_second_engine_on_one_service_refuses() {
    let dir = scratch("two-serves");
    let data = live_dataset(&dir, "1");
    let service = format!("sonocal-test-two-{}", std::process::id());
    let dog = Watchdog::new(Duration::from_secs(60));
    let (mut first, log) = start_serve(&dog, &data, &service, &[]);
    let second = bin()
        .args(["serve", data.to_str().unwrap(), "--service", &service])
        .output()
        .expect("second serve");
    let stderr = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("another engine already serves") && stderr.contains(&service),
        "{stderr}"
    );
    assert!(sonocal_ipc::terminate(first.id()));
    assert!(first.wait().expect("serve").success());
    let _ = log.join();
}

/// Frames arriving faster than the engine detects them (published as fast as the frame
/// grabber can, four passes) beside a tracker at 4× real time: the engine loses frames —
/// the oldest, counted — but reads the tracker between any two frames, so no tracker
/// sample is lost. (It once drained every queued frame before looking at the tracker
/// again: under such a flood the tracker's queue overflowed and the frames that followed
/// had no pose.)
#[test]
fn a_flood_of_frames_never_starves_the_tracker() {
    let _one_at_a_time = heavy();
    let dir = scratch("frame-flood");
    let data = live_dataset(&dir, "2");
    let service = format!("sonocal-test-flood-{}", std::process::id());
    let dog = Watchdog::new(Duration::from_secs(120));
    let (serve, log) = start_serve(
        &dog,
        &data,
        &service,
        &["--idle-exit", "2", "--estimate", "none", "--backend", "cpu"],
    );
    let mut frames = dog.spawn(
        bin()
            .arg("acquire")
            .arg(&data)
            .args(["--frames", "--rate", "max", "--repeat", "4"])
            .args(["--service", &service])
            .stderr(Stdio::piped()),
    );
    let mut poses = acquire(&dog, &data, "--poses", "4", &service);
    assert!(frames.wait().expect("frames").success());
    assert!(poses.wait().expect("poses").success());
    let log = serve_log(serve, log);
    // The flood happened: the engine could not keep up with the frames.
    assert!(
        summary_count(&log, " dropped,") > 0,
        "no frame was lost: no flood\n{log}"
    );
    assert_eq!(summary_count(&log, " tracker samples dropped"), 0, "{log}");
    assert_eq!(
        summary_count(&log, " poses,"),
        csv_rows(&data, "poses.csv"),
        "{log}"
    );
}

/// A subscriber slower than the publisher loses the oldest frames (the sample numbers
/// show the gap) and the publisher never waits for it.
#[test]
fn a_slow_subscriber_loses_the_oldest_frames_and_never_stalls_acquisition() {
    use sonocal_ipc as ipc;
    let dir = scratch("slow");
    let data = live_dataset(&dir, "2");
    let service = format!("sonocal-test-slow-{}", std::process::id());
    let names = ipc::Names::new(&service);
    let node = ipc::node("sonocal-test-slow").expect("node");
    let frames = ipc::frames_service(&node, &names).expect("frames");
    let sub = frames.subscriber_builder().create().expect("subscriber");
    let dog = Watchdog::new(Duration::from_secs(120));
    let mut publisher = acquire(&dog, &data, "--frames", "max", &service);
    // Take one frame every 20 ms while the publisher runs flat out.
    let mut seen: Vec<u64> = Vec::new();
    while publisher.try_wait().expect("wait").is_none() {
        std::thread::sleep(Duration::from_millis(20));
        if let Some(s) = sub.receive().expect("receive") {
            seen.push(s.user_header().sample);
        }
    }
    let taken_while_running = seen.len();
    assert!(publisher.wait().expect("publisher").success());
    // The publisher finished all 360 frames while this subscriber had taken only a few: it
    // never waited for it.
    assert!(taken_while_running < 360, "{taken_while_running}");
    while let Some(s) = sub.receive().expect("receive") {
        seen.push(s.user_header().sample);
    }
    assert!(seen.len() < 360, "some frames were lost: {}", seen.len());
    assert!(seen.windows(2).all(|w| w[1] > w[0]), "in order");
    assert!(
        seen.windows(2).any(|w| w[1] > w[0] + 1),
        "a gap shows the lost frames"
    );
    assert_eq!(
        *seen.last().expect("frames"),
        359,
        "the newest frame is kept"
    );
}

/// The engine killed with SIGKILL and started again: acquisition neither blocks nor
/// notices, and the new engine recalibrates what comes after. Acquisition started before
/// any engine: its first samples are simply not kept.
#[test]
fn the_engine_can_die_and_come_back_and_start_after_acquisition() {
    let dir = scratch("engine-restart");
    let data = live_dataset(&dir, "2");
    let service = format!("sonocal-test-restart-{}", std::process::id());
    let dog = Watchdog::new(Duration::from_secs(150));
    // Acquisition first, no engine yet.
    let mut frames = acquire(&dog, &data, "--frames", "2", &service);
    let mut poses = acquire(&dog, &data, "--poses", "2", &service);
    std::thread::sleep(Duration::from_millis(800));
    let (mut first, _log1) = start_serve(&dog, &data, &service, &[]);
    std::thread::sleep(Duration::from_millis(1200));
    assert!(Command::new("kill")
        .args(["-9", &first.id().to_string()])
        .status()
        .expect("kill")
        .success());
    let _ = first.wait();
    // A new engine; it finishes once the input stops.
    let out = dir.join("live.json");
    let (mut second, log2) = start_serve(
        &dog,
        &data,
        &service,
        &["--idle-exit", "2", "--json", out.to_str().unwrap()],
    );
    for (what, child) in [("frames", &mut frames), ("poses", &mut poses)] {
        let st = child.wait().expect("acquire");
        assert!(
            st.success(),
            "acquire {what} noticed the engine dying: {st:?}"
        );
    }
    let st = second.wait().expect("second serve");
    let log2 = log2.join().expect("log");
    assert!(st.success(), "{log2}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).expect("live.json")).expect("json");
    let solved = v["phases"].as_array().expect("phases").len();
    assert!(
        solved > 20,
        "the second engine recalibrated what came after it started: {solved} phases\n{log2}"
    );
}

/// The frame publisher killed with SIGKILL and started again: the engine notices the
/// restart (its sample numbers begin again), refuses the frames it already had, and goes
/// on recalibrating with the new ones.
#[test]
fn a_killed_publisher_is_noticed_and_its_restart_picked_up() {
    let dir = scratch("publisher-restart");
    let data = live_dataset(&dir, "2");
    let service = format!("sonocal-test-pubkill-{}", std::process::id());
    let dog = Watchdog::new(Duration::from_secs(150));
    let out = dir.join("live.json");
    let (mut serve, log) = start_serve(
        &dog,
        &data,
        &service,
        &["--idle-exit", "2", "--json", out.to_str().unwrap()],
    );
    let mut poses = acquire(&dog, &data, "--poses", "2", &service);
    let mut frames = acquire(&dog, &data, "--frames", "2", &service);
    std::thread::sleep(Duration::from_millis(1500));
    assert!(Command::new("kill")
        .args(["-9", &frames.id().to_string()])
        .status()
        .expect("kill")
        .success());
    let _ = frames.wait();
    std::thread::sleep(Duration::from_millis(300));
    let mut again = acquire(&dog, &data, "--frames", "2", &service);
    assert!(again.wait().expect("restarted frames").success());
    assert!(poses.wait().expect("poses").success());
    let st = serve.wait().expect("serve");
    let log = log.join().expect("log");
    assert!(st.success(), "{log}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).expect("live.json")).expect("json");
    assert!(
        v["live"]["publisher_restarts"].as_u64().expect("restarts") >= 1,
        "{}\n{log}",
        v["live"]
    );
    assert!(
        v["live"]["rejected"].as_u64().expect("rejected") > 0,
        "frames it already had are refused"
    );
    let solved = v["phases"].as_array().expect("phases").len();
    assert!(
        solved > 90,
        "recalibration went on after the restart: {solved} phases\n{log}"
    );
}
