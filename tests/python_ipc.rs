//! Python acquisition (python/sonocal_ipc, python/examples/acquire.py) with iceoryx2's own
//! Python bindings from PyPI: the twins' layouts are ipc/layout.json's (as the Rust types'
//! are, ipc/src/lib.rs); `acquire.py` driving `serve` gives the per-phase results that
//! `calibrate` — and so `sonocal acquire`, tests/ipc_live.rs — gives; and services the
//! Python side creates first are ones `serve` opens.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::process::{Command, Stdio};
use std::time::Duration;

use common::live::{calibrate_offline, serve_log, start_serve, Watchdog};
use common::{p, scratch};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

#[test]
fn the_python_twins_have_the_layouts_of_layout_json() {
    let Some(py) = common::python("sonocal_ipc layout test") else {
        return;
    };
    let o = Command::new(&py)
        .arg(format!("{ROOT}/tests/python/test_sonocal_ipc.py"))
        .arg(ROOT)
        .output()
        .expect("python");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("4 messages match"));
}

#[test]
fn acquire_py_drives_serve_to_calibrates_answers() {
    let Some(py) = common::python("Python acquisition test") else {
        return;
    };
    let d = scratch("python-acquire");
    let data = d.join("ds");
    common::simulated_with(
        &data,
        &["--cycles", "2", "--fidelity", "realistic", "--seed", "7"],
    );
    let offline = d.join("offline.json");
    calibrate_offline(&data, &offline, &[]);
    let dog = Watchdog::new(Duration::from_secs(150));
    let service = format!("sonocal-test-py-{}", std::process::id());
    let live = d.join("live.json");
    let (serve, log) = start_serve(
        &dog,
        &data,
        &service,
        &["--cycles", "2", "--estimate", "none", "--json", p(&live)],
    );
    let acq = dog.spawn(
        Command::new(&py)
            .arg(format!("{ROOT}/python/examples/acquire.py"))
            // Real time, as an acquisition process runs (tests/ipc_live.rs replays faster).
            .args([p(&data), "--service", &service, "--rate", "real"])
            .stderr(Stdio::piped()),
    );
    let log = serve_log(serve, log);
    let a = acq.wait_with_output().expect("acquire.py");
    assert!(a.status.success(), "{}", String::from_utf8_lossy(&a.stderr));
    assert!(
        log.contains("0 dropped, 0 tracker samples dropped, 0 rejected"),
        "{log}"
    );
    let phases = |f: &std::path::Path| common::json(f)["phases"].as_array().unwrap().clone();
    let (x, y) = (phases(&live), phases(&offline));
    assert_eq!(x.len(), 180);
    assert_eq!(x, y, "acquire.py → serve differs from calibrate");
}

#[test]
fn services_the_python_side_creates_first_are_ones_serve_opens() {
    let Some(py) = common::python("Python service settings test") else {
        return;
    };
    let d = scratch("python-first");
    let data = d.join("ds");
    common::simulated(&data);
    let service = format!("sonocal-test-pyfirst-{}", std::process::id());
    let dog = Watchdog::new(Duration::from_secs(60));
    let code = format!(
        "import sys, time; sys.path.insert(0, {:?}); import sonocal_ipc; \
         a = sonocal_ipc.Acquisition({service:?}, 64, 48); print('open', flush=True); \
         sys.stdin.read(); a.close()",
        format!("{ROOT}/python")
    );
    let mut holder = dog.spawn(
        Command::new(&py)
            .args(["-c", &code])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped()),
    );
    let mut out = std::io::BufReader::new(holder.stdout.take().unwrap());
    let mut line = String::new();
    std::io::BufRead::read_line(&mut out, &mut line).unwrap();
    assert_eq!(line.trim(), "open");
    // `start_serve` fails unless serve opens every service and subscribes.
    let (serve, log) = start_serve(&dog, &data, &service, &["--cycles", "1"]);
    // At once: the signal handlers are installed with serve's node, before it says it is
    // waiting (iceoryx2 itself installs them lazily, and a SIGTERM here once killed serve).
    sonocal_ipc::terminate(serve.id());
    let mut serve = serve;
    assert!(serve.wait().unwrap().success(), "{}", log.join().unwrap());
    drop(holder.stdin.take());
    assert!(holder.wait().unwrap().success());
}
