//! `serve --igtl-listen`'s server (sonocal::stream::ResultServer) with several clients: one
//! that reads gets every message in order; one that stops reading fills its queue and is
//! dropped, and the engine's calls never wait for it.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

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
