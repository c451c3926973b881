//! The live stack as real processes over iceoryx2: `serve`, and `acquire --frames` and
//! `acquire --poses` as separate processes, on a unique service name, under a watchdog.
//! Replaying a dataset through it gives `calibrate`'s per-phase results.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sonocal"));
    c.env("NO_COLOR", "1").env("XDG_RUNTIME_DIR", "/tmp");
    c
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sonocal-ipc-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch");
    d
}

/// Kills every registered child if the test runs past `limit` (a hang must fail, not block CI).
struct Watchdog {
    children: Arc<Mutex<Vec<u32>>>,
}

impl Watchdog {
    fn new(limit: Duration) -> Self {
        let children: Arc<Mutex<Vec<u32>>> = Arc::default();
        let c = children.clone();
        std::thread::spawn(move || {
            std::thread::sleep(limit);
            for pid in c.lock().map(|v| v.clone()).unwrap_or_default() {
                let _ = Command::new("kill").args(["-9", &pid.to_string()]).status();
            }
        });
        Watchdog { children }
    }

    fn spawn(&self, cmd: &mut Command) -> Child {
        let child = cmd.spawn().expect("spawn");
        self.children.lock().expect("lock").push(child.id());
        child
    }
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
    let dir = scratch("replay");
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
    let st = bin()
        .args([
            "calibrate",
            data.to_str().unwrap(),
            "--backend",
            "cpu",
            "--json",
            offline.to_str().unwrap(),
        ])
        .output()
        .expect("calibrate");
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );

    let service = format!("sonocal-test-{}", std::process::id());
    let live = dir.join("live.json");
    let dog = Watchdog::new(Duration::from_secs(120));
    let mut serve = dog.spawn(
        bin()
            .args([
                "serve",
                data.to_str().unwrap(),
                "--service",
                &service,
                "--cycles",
                "2",
                "--json",
                live.to_str().unwrap(),
            ])
            .stderr(Stdio::piped()),
    );
    // Wait until the engine's subscribers exist (samples sent before are not kept).
    let mut err = BufReader::new(serve.stderr.take().expect("stderr"));
    let mut line = String::new();
    err.read_line(&mut line).expect("serve starts");
    assert!(line.contains("waiting on"), "{line}");
    let log = std::thread::spawn(move || {
        let mut rest = String::new();
        for l in err.lines().map_while(Result::ok) {
            rest.push_str(&l);
            rest.push('\n');
        }
        rest
    });
    let acquire = |what: &str| {
        dog.spawn(bin().args([
            "acquire",
            data.to_str().unwrap(),
            what,
            "--rate",
            "4",
            "--service",
            &service,
        ]))
    };
    let mut frames = acquire("--frames");
    let mut poses = acquire("--poses");
    assert!(frames.wait().expect("frames").success());
    assert!(poses.wait().expect("poses").success());
    let status = serve.wait().expect("serve");
    let log = log.join().expect("log");
    assert!(status.success(), "serve failed:\n{log}");
    assert!(log.contains("0 dropped, 0 rejected"), "{log}");

    let (a, ca) = phases(&live);
    let (b, cb) = phases(&offline);
    assert_eq!(a.len(), 180);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x, y, "live and offline phase differ");
    }
    assert_eq!(ca["cr_mm"], cb["cr_mm"]);
    assert_eq!(ca["tre_mm"], cb["tre_mm"]);
}

/// `sonocal demo --live`: one command starts the acquisition processes and the engine,
/// runs two cycles in real time, prints the tables, and leaves nothing running.
#[test]
fn demo_live_runs_two_cycles_and_stops_everything() {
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
        "cycle 1 published",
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
