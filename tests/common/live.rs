//! The live stack's processes for the tests that run it: the binary, a watchdog that
//! kills what a hung or failed test started, `serve` started and awaited.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The `sonocal` binary, quiet and with a runtime folder for Mesa.
pub fn bin() -> Command {
    let mut c = Command::new(super::binary());
    c.env("NO_COLOR", "1").env("XDG_RUNTIME_DIR", "/tmp");
    c
}

/// `sonocal calibrate DATA --estimate none --json OUT` with `extra` arguments, which must
/// succeed: the offline answers a live run is compared with (live, a cycle's phases use the
/// estimates refreshed from the cycles before it, so both go without).
pub fn calibrate_offline(data: &Path, out: &Path, extra: &[&str]) {
    let o = bin()
        .arg("calibrate")
        .arg(data)
        .args(["--estimate", "none", "--json"])
        .arg(out)
        .args(extra)
        .output()
        .expect("calibrate");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// Kills every registered child if the test runs past `limit` (a hang must fail, not block CI).
pub struct Watchdog {
    children: Arc<Mutex<Vec<u32>>>,
}

impl Watchdog {
    pub fn new(limit: Duration) -> Self {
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

    pub fn spawn(&self, cmd: &mut Command) -> Child {
        let child = cmd.spawn().expect("spawn");
        self.children.lock().expect("lock").push(child.id());
        child
    }
}

impl Drop for Watchdog {
    /// A test that fails (panics) leaves none of its processes behind: every child that
    /// still runs a sonocal command is killed.
    fn drop(&mut self) {
        for pid in self.children.lock().map(|v| v.clone()).unwrap_or_default() {
            let ours = std::fs::read(format!("/proc/{pid}/cmdline"))
                .is_ok_and(|c| String::from_utf8_lossy(&c).contains("sonocal"));
            if ours {
                let _ = Command::new("kill").args(["-9", &pid.to_string()]).status();
            }
        }
    }
}

/// Starts `sonocal serve` on `dir`'s dataset.json and returns once its subscribers exist.
pub fn start_serve(
    dog: &Watchdog,
    dir: &Path,
    service: &str,
    extra: &[&str],
) -> (Child, std::thread::JoinHandle<String>) {
    let (child, log, _) = start_serve_head(dog, dir, service, extra);
    (child, log)
}

/// Waits for `serve` to end by itself, asserts it succeeded, and returns what it said.
pub fn serve_log(mut serve: Child, log: std::thread::JoinHandle<String>) -> String {
    let status = serve.wait().expect("serve");
    let log = log.join().expect("log");
    assert!(
        status.success(),
        "serve failed:
{log}"
    );
    log
}

/// [`start_serve`], also returning what serve said before it subscribed (the backend, the
/// OpenIGTLink address).
pub fn start_serve_head(
    dog: &Watchdog,
    dir: &Path,
    service: &str,
    extra: &[&str],
) -> (Child, std::thread::JoinHandle<String>, String) {
    let mut serve = dog.spawn(
        bin()
            .arg("serve")
            .arg(dir)
            .args(["--service", service])
            .args(extra)
            .stderr(Stdio::piped()),
    );
    let mut err = BufReader::new(serve.stderr.take().expect("stderr"));
    // Lines before (the backend chosen) go to the log.
    let mut head = String::new();
    loop {
        let mut line = String::new();
        let n = err.read_line(&mut line).expect("serve starts");
        assert!(n > 0, "serve ended before subscribing:\n{head}");
        if line.contains("waiting on") {
            break;
        }
        head.push_str(&line);
    }
    let said = head.clone();
    let log = std::thread::spawn(move || {
        let mut rest = head;
        for l in err.lines().map_while(Result::ok) {
            rest.push_str(&l);
            rest.push('\n');
        }
        rest
    });
    (serve, log, said)
}

/// A simulated recording for the live tests: the default (realistic) rig, `cycles`
/// breathing cycles, seed 11, in `dir/dataset`.
pub fn live_dataset(dir: &Path, cycles: &str) -> std::path::PathBuf {
    let data = dir.join("dataset");
    super::simulated_with(
        &data,
        &[
            "--cycles",
            cycles,
            "--fidelity",
            "realistic",
            "--seed",
            "11",
        ],
    );
    data
}

/// `sonocal acquire DATA WHAT --rate RATE --service SERVICE` under the watchdog, its
/// stderr piped.
pub fn acquire(dog: &Watchdog, data: &Path, what: &str, rate: &str, service: &str) -> Child {
    dog.spawn(
        bin()
            .arg("acquire")
            .arg(data)
            .args([what, "--rate", rate, "--service", service])
            .stderr(Stdio::piped()),
    )
}

/// A number of serve's last summary line (`serve: N frames, N poses, …; N dropped, N
/// tracker samples dropped, …`): the one just before `what` (e.g. `" poses,"`).
pub fn summary_count(log: &str, what: &str) -> u64 {
    let summary = log
        .lines()
        .rfind(|l| l.contains(" tracker samples dropped"))
        .unwrap_or_else(|| panic!("no summary:\n{log}"));
    let at = summary
        .find(what)
        .unwrap_or_else(|| panic!("{what}: {summary}"));
    summary[..at]
        .trim_end()
        .rsplit(|c: char| !c.is_ascii_digit())
        .next()
        .and_then(|d| d.parse().ok())
        .unwrap_or_else(|| panic!("{what}: {summary}"))
}

/// The data rows of a dataset's CSV file (`frames.csv`, `poses.csv`).
pub fn csv_rows(data: &Path, file: &str) -> u64 {
    let text = std::fs::read_to_string(data.join(file)).expect("csv");
    text.lines().count().saturating_sub(1) as u64
}
