//! `serve --igtl-listen`'s server (sonocal::stream::ResultServer) with several clients: one
//! that reads gets every message in order; one that stops reading fills its queue and is
//! dropped, and the engine's calls never wait for it.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::net::TcpStream;
use std::sync::Arc;
use std::time::{Duration, Instant};

use sonocal::stream::ResultServer;
use sonocal_igtl::{meta_value, split_body, Reader, Transform};
use sonocal_ipc::PhaseMsg;

fn phase(k: u32) -> PhaseMsg {
    let mut m = PhaseMsg {
        cycle: k / 90,
        phase: k % 90,
        solved: 1,
        stop: 1,
        iterations: 40,
        theta_rad: 0.1,
        fitness: 0.25,
        ..PhaseMsg::default()
    };
    for s in 0..2 {
        let mut t = [0.0; 16];
        for i in 0..4 {
            t[i * 5] = 1.0;
        }
        t[3] = k as f64;
        t[7] = s as f64;
        m.image_to_breast[s] = t;
    }
    m
}

#[test]
fn a_client_that_stops_reading_is_dropped_and_the_others_get_everything() {
    let server = ResultServer::bind("127.0.0.1:0", Arc::new(|m: &str| eprintln!("{m}")));
    let mut server = server.expect("bind");
    let addr = server.local_addr();
    // One that never reads.
    let _stalled = TcpStream::connect(addr).expect("connect");
    // One that reads everything, in a thread, until the server closes.
    let reader = std::thread::spawn(move || {
        let sock = TcpStream::connect(addr).expect("connect");
        let mut r = Reader::new(sock, 1 << 20);
        let mut got: Vec<(String, f32, String)> = Vec::new();
        while let Some(h) = r.next_header().expect("header") {
            let body = r.body().expect("CRC").to_vec();
            let b = split_body(&h, &body).expect("body");
            if h.type_name.as_str() == "TRANSFORM" {
                let t = Transform::decode(b.content).expect("transform");
                let phase = meta_value(&b.metadata, "SonocalPhase")
                    .unwrap_or("")
                    .to_string();
                got.push((h.device_name.as_str().into_owned(), t.0[9], phase));
            }
        }
        got
    });
    let until = Instant::now() + Duration::from_secs(10);
    while server.clients() < 2 {
        assert!(Instant::now() < until, "the clients were not accepted");
        std::thread::sleep(Duration::from_millis(10));
    }
    // Phases until the stalled client's socket buffers and queue are full: it is dropped.
    let mut sent = 0u32;
    let until = Instant::now() + Duration::from_secs(60);
    while server.counts().dropped_slow == 0 {
        assert!(
            Instant::now() < until,
            "the stalled client was never dropped"
        );
        server.phase(&phase(sent));
        sent += 1;
        if sent % 50 == 0 {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    for _ in 0..100 {
        server.phase(&phase(sent));
        sent += 1;
    }
    let counts = server.counts();
    assert_eq!((counts.clients, counts.dropped_slow), (2, 1));
    assert_eq!(server.clients(), 1);
    drop(server);
    let got = reader.join().expect("reader");
    assert_eq!(
        got.len(),
        2 * sent as usize,
        "the reading client lost messages"
    );
    for (k, (device, tx, phase)) in got.iter().enumerate() {
        let p = (k / 2) as u32;
        assert_eq!(device, &format!("ImageToBreast_C{}", k % 2 + 1));
        assert_eq!(*tx, p as f32);
        assert_eq!(phase, &(p % 90).to_string());
    }
}

#[test]
fn an_unsolved_phase_sends_nothing() {
    let mut server = ResultServer::bind("127.0.0.1:0", Arc::new(|_: &str| {})).expect("bind");
    let sock = TcpStream::connect(server.local_addr()).expect("connect");
    let until = Instant::now() + Duration::from_secs(10);
    while server.clients() < 1 {
        assert!(Instant::now() < until);
        std::thread::sleep(Duration::from_millis(10));
    }
    server.phase(&PhaseMsg::default());
    server.phase(&phase(3));
    drop(server);
    let mut r = Reader::new(sock, 1 << 20);
    let mut n = 0;
    while r.next_header().expect("header").is_some() {
        r.body().expect("body");
        n += 1;
    }
    assert_eq!(n, 2, "only the solved phase's two transforms");
}

/// The descriptors this process holds now.
fn open_fds() -> usize {
    std::fs::read_dir("/proc/self/fd").map_or(0, |d| d.count())
}

/// Clients that connect and close at once are reaped within moments, whether or not a
/// result is sent meanwhile (each held a thread and two descriptors until the next
/// message: 600 churns took serve to its descriptor limit, and it received nothing
/// more); past `MAX_CLIENTS` the rest are told so and closed; a client that reads gets
/// every phase throughout.
#[test]
fn churning_clients_are_reaped_and_capped_and_a_reader_gets_everything() {
    use sonocal::stream::{MAX_CLIENTS, REAP_INTERVAL};
    let mut server = ResultServer::bind("127.0.0.1:0", Arc::new(|_: &str| {})).expect("bind");
    let addr = server.local_addr();
    let reader = std::thread::spawn(move || {
        let mut r = Reader::new(TcpStream::connect(addr).expect("connect"), 1 << 20);
        let mut n = 0usize;
        while let Some(h) = r.next_header().expect("header") {
            r.body().expect("CRC");
            n += (h.type_name.as_str() == "TRANSFORM") as usize;
        }
        n
    });
    let until = Instant::now() + Duration::from_secs(10);
    while server.clients() < 1 {
        assert!(Instant::now() < until, "the reader was not accepted");
        std::thread::sleep(Duration::from_millis(10));
    }
    let before = open_fds();
    let mut sent = 0u32;
    let t0 = Instant::now();
    for k in 0..5_000 {
        drop(TcpStream::connect(addr).expect("connect"));
        if k % 1000 == 0 {
            server.phase(&phase(sent));
            sent += 1;
        }
    }
    eprintln!("5000 churns in {:?}", t0.elapsed());
    // Every churned client reaped: the server holds the reader only, and no more
    // descriptors than before the churn.
    let until = Instant::now() + Duration::from_secs(20);
    while server.clients() > 1 || open_fds() > before + 2 {
        assert!(
            Instant::now() < until,
            "{} clients, {} descriptors (before the churn {before})",
            server.clients(),
            open_fds()
        );
        std::thread::sleep(REAP_INTERVAL);
    }
    eprintln!("reaped after {:?}", t0.elapsed());
    // Past the cap a client is refused with a STATUS; under it, served.
    let refused = server.counts().refused;
    let held: Vec<TcpStream> = (0..MAX_CLIENTS + 3)
        .map(|_| TcpStream::connect(addr).expect("connect"))
        .collect();
    let until = Instant::now() + Duration::from_secs(10);
    while server.counts().refused < refused + 4 || server.clients() < MAX_CLIENTS {
        assert!(Instant::now() < until, "{:?}", server.counts());
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(server.clients(), MAX_CLIENTS);
    drop(held);
    for _ in 0..50 {
        server.phase(&phase(sent));
        sent += 1;
    }
    let counts = server.counts();
    drop(server);
    assert_eq!(
        reader.join().expect("reader"),
        2 * sent as usize,
        "the reading client lost phases ({counts:?})"
    );
}

/// `igtl-acquire --give-up S` gives up when no connection carries a message for S
/// seconds, also against a server that accepts and closes at once (it reconnected for
/// ever): exit 1, saying why.
#[test]
fn igtl_acquire_gives_up_on_a_server_that_closes_at_once() {
    let dir = common::scratch("giveup");
    let meta = sonocal::DatasetMeta::paper_default();
    std::fs::write(
        dir.join("dataset.json"),
        sonocal::io::dataset::meta_json(&meta),
    )
    .expect("meta");
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let port = listener.local_addr().expect("addr").port();
    listener.set_nonblocking(true).expect("nonblocking");
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let closer = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut n = 0;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                match listener.accept() {
                    Ok((s, _)) => {
                        drop(s);
                        n += 1;
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(10)),
                }
            }
            n
        })
    };
    let mut child = std::process::Command::new(common::binary())
        .arg("igtl-acquire")
        .arg(dir.join("dataset.json"))
        .args(["--connect", &format!("127.0.0.1:{port}"), "--give-up", "2"])
        .args([
            "--service",
            &format!("sonocal-test-giveup-{}", std::process::id()),
        ])
        .env("XDG_RUNTIME_DIR", "/tmp")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("igtl-acquire");
    let until = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break Some(s);
        }
        if Instant::now() > until {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let connections = closer.join().expect("closer");
    let mut err = String::new();
    use std::io::Read;
    let _ = child
        .stderr
        .take()
        .expect("stderr")
        .read_to_string(&mut err);
    let status = status
        .unwrap_or_else(|| panic!("still running after 30 s ({connections} connections):\n{err}"));
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(err.contains("no message for"), "{err}");
    assert!(connections >= 1, "{err}");
}

/// `igtl-replay` drops a client that stops reading after a bounded wait (it blocked for
/// ever on the socket): exit 1, saying so.
#[test]
fn igtl_replay_drops_a_client_that_stops_reading() {
    let dir = common::scratch("replay-stall");
    let data = dir.join("data");
    common::simulated(&data);
    let mut child = std::process::Command::new(common::binary())
        .arg("igtl-replay")
        .arg(&data)
        .args(["--listen", "0", "--rate", "max"])
        .env("XDG_RUNTIME_DIR", "/tmp")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("igtl-replay");
    use std::io::BufRead;
    let mut err = std::io::BufReader::new(child.stderr.take().expect("stderr"));
    let mut line = String::new();
    let addr = loop {
        line.clear();
        assert!(err.read_line(&mut line).expect("read") > 0, "replay ended");
        if let Some(a) = line.trim().strip_prefix("igtl-replay: listening on ") {
            break a.to_string();
        }
    };
    // A client that connects and never reads.
    let stalled = TcpStream::connect(&addr).expect("connect");
    let until = Instant::now() + Duration::from_secs(40);
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break Some(s);
        }
        if Instant::now() > until {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    drop(stalled);
    let mut rest = String::new();
    use std::io::Read;
    let _ = err.read_to_string(&mut rest);
    let status = status.unwrap_or_else(|| panic!("igtl-replay still waiting after 40 s:\n{rest}"));
    assert_eq!(status.code(), Some(1), "{rest}");
    assert!(rest.contains("read nothing for"), "{rest}");
}
