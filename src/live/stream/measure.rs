//! Measurements of the transport for `sonocal bench`: iceoryx2's latency from `send` to a
//! waiting subscriber, and the machine's floor for waking a sleeping thread at all.

use std::time::{Duration, Instant};

use sonocal_ipc::{self as ipc, FrameHeader, Names};

use super::waiting::{io2, ipc_err};
use crate::error::{Error, Result};

/// Transport alone: `samples` 640×480 frames published at `rate_hz` from one thread,
/// received by another that waits on the wake-up event; each latency (ns) from just
/// before `send` to the subscriber holding the sample, sorted.
pub fn transport_latency(names: &Names, samples: usize, rate_hz: f64) -> Result<Vec<u64>> {
    const W: usize = 640;
    const H: usize = 480;
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<()>();
    let sub_names = names.clone();
    let receiver = std::thread::spawn(move || -> Result<Vec<u64>> {
        let mut out = Vec::with_capacity(samples);
        take_frames(
            "sonocal-bench-sub",
            &sub_names,
            &ready_tx,
            Duration::from_secs(30),
            |h, now| {
                out.push(now.saturating_sub(h.published_ns));
                out.len() < samples
            },
        )?;
        Ok(out)
    });
    let _ = ready_rx.recv_timeout(Duration::from_secs(10));
    let node = ipc::node("sonocal-bench-pub").map_err(ipc_err)?;
    let frames = ipc::frames_service(&node, names).map_err(ipc_err)?;
    let wake = ipc::engine_wake(&node, names).map_err(ipc_err)?;
    let publisher = ipc::frame_publisher(&frames, W * H).map_err(ipc_err)?;
    let notifier = ipc::notifier(&wake).map_err(ipc_err)?;
    let period = Duration::from_secs_f64(1.0 / rate_hz.max(1.0));
    for k in 0..samples {
        let sample = publisher.loan_slice_uninit(W * H).map_err(io2("loan"))?;
        let mut sample = sample.write_from_fn(|i| (i + k) as u8);
        *sample.user_header_mut() = FrameHeader {
            sequence: 1,
            frame: k as u32,
            width: W as u32,
            height: H as u32,
            timestamp_ns: 0,
            sample: k as u64,
            published_ns: ipc::wall_ns(),
        };
        sample.send().map_err(io2("send"))?;
        let _ = notifier.notify();
        std::thread::sleep(period);
    }
    let mut lat = receiver
        .join()
        .map_err(|_| Error::Invalid("the transport bench's receiver panicked".into()))??;
    lat.sort_unstable();
    Ok(lat)
}

/// A frames subscriber on `names` (its own node, `role`) waiting on the engine's wake-up:
/// says `ready` once it exists, then hands each frame's header and the wall clock when it
/// was held to `take`, until `take` returns false or `limit` has passed.
fn take_frames(
    role: &str,
    names: &Names,
    ready: &std::sync::mpsc::Sender<()>,
    limit: Duration,
    mut take: impl FnMut(FrameHeader, u64) -> bool,
) -> Result<()> {
    let node = ipc::node(role).map_err(ipc_err)?;
    let frames = ipc::frames_service(&node, names).map_err(ipc_err)?;
    let wake = ipc::engine_wake(&node, names).map_err(ipc_err)?;
    let sub = frames
        .subscriber_builder()
        .create()
        .map_err(io2("subscriber"))?;
    let listener = ipc::listener(&wake).map_err(ipc_err)?;
    let _ = ready.send(());
    let deadline = Instant::now() + limit;
    while Instant::now() < deadline {
        let _ = listener.timed_wait(|_| {}, Duration::from_millis(100));
        while let Some(s) = sub.receive().map_err(io2("receive"))? {
            if !take(*s.user_header(), ipc::wall_ns()) {
                return Ok(());
            }
        }
    }
    Ok(())
}

/// What waking a sleeping thread costs on this machine, without iceoryx2: the floor
/// under [`transport_latency`]. `samples` wake-ups at `rate_hz` from one thread to
/// another, each latency (ns) sorted; first through a futex (park/unpark, the cheapest
/// wake-up there is), then through a unix datagram socket (what an iceoryx2 event is).
pub fn wake_floor(samples: usize, rate_hz: f64) -> Result<(Vec<u64>, Vec<u64>)> {
    use std::os::unix::net::UnixDatagram;
    use std::sync::atomic::{AtomicU64, Ordering};
    let period = Duration::from_secs_f64(1.0 / rate_hz.max(1.0));
    let t0 = Instant::now();
    let now = move || t0.elapsed().as_nanos() as u64;
    let join = |h: std::thread::JoinHandle<Vec<u64>>| {
        h.join()
            .map_err(|_| Error::Invalid("the wake-up bench's receiver panicked".into()))
    };

    let stamp = std::sync::Arc::new(AtomicU64::new(0));
    let seen = stamp.clone();
    let receiver = std::thread::spawn(move || {
        let mut out = Vec::with_capacity(samples);
        let deadline = Instant::now() + Duration::from_secs(30);
        while out.len() < samples && Instant::now() < deadline {
            std::thread::park_timeout(Duration::from_millis(100));
            let s = seen.swap(0, Ordering::AcqRel);
            if s != 0 {
                out.push(now().saturating_sub(s));
            }
        }
        out
    });
    std::thread::sleep(Duration::from_millis(20));
    for _ in 0..samples {
        stamp.store(now().max(1), Ordering::Release);
        receiver.thread().unpark();
        std::thread::sleep(period);
    }
    let mut futex = join(receiver)?;

    let (tx, rx) = UnixDatagram::pair().map_err(|e| Error::io("unix datagram pair", e))?;
    let _ = rx.set_read_timeout(Some(Duration::from_secs(1)));
    let receiver = std::thread::spawn(move || {
        let mut out = Vec::with_capacity(samples);
        let mut buf = [0u8; 8];
        while out.len() < samples {
            match rx.recv(&mut buf) {
                Ok(8) => out.push(now().saturating_sub(u64::from_le_bytes(buf))),
                Ok(_) => {}
                Err(_) => break,
            }
        }
        out
    });
    std::thread::sleep(Duration::from_millis(20));
    for _ in 0..samples {
        let _ = tx.send(&now().to_le_bytes());
        std::thread::sleep(period);
    }
    let mut datagram = join(receiver)?;
    futex.sort_unstable();
    datagram.sort_unstable();
    Ok((futex, datagram))
}

/// The OpenIGTLink bridge (`igtl-acquire`) measured for `sonocal bench`.
#[derive(Debug, Clone)]
pub struct IgtlMeasure {
    /// One 640×480 IMAGE (header version 2, with metadata) decoded from memory into a
    /// loaned shared-memory sample and published: the mean of each of five runs of
    /// [`IGTL_DECODE_MESSAGES`] messages, ns, sorted.
    pub decode_ns: Vec<u64>,
    /// Unpaced over localhost TCP: frames sent, seconds from the first byte to the last
    /// frame received, frames received, frames lost (gaps in the sample numbers).
    pub frames: usize,
    pub seconds: f64,
    pub received: usize,
    pub lost: u64,
    /// Paced: from the start of the server's write to the subscriber holding the sample
    /// (socket, decode and CRC, publish, wake-up), ns, sorted.
    pub latency_ns: Vec<u64>,
    pub rate_hz: f64,
}

/// Messages per decode run of [`igtl_bridge`].
pub const IGTL_DECODE_MESSAGES: usize = 100;

/// A 640×480 IMAGE as PlusServer sends it, with `SonocalFrame` metadata; its header
/// timestamp `t_ns`.
fn igtl_image(frame: u32, t_ns: u64, pixels: &[u8]) -> Result<Vec<u8>> {
    use sonocal_igtl::{encode_message, timestamp_from_nanos, Envelope, Image, Meta, Name};
    let f = frame.to_string();
    let meta = [Meta {
        key: b"SonocalFrame",
        encoding: 3,
        value: f.as_bytes(),
    }];
    let img = Image::grey8(640, 480, [0.1148; 2], [0.0; 3], pixels);
    let bad = |e: sonocal_igtl::Error| Error::Invalid(format!("encoding an IMAGE: {e}"));
    let env = Envelope {
        version: 2,
        type_name: Name::new("IMAGE").map_err(bad)?,
        device_name: Name::new("Image_Reference").map_err(bad)?,
        timestamp: timestamp_from_nanos(t_ns),
        msg_id: frame,
        metadata: Some(&meta),
    };
    let mut out = Vec::with_capacity(640 * 480 + 200);
    encode_message(&mut out, &env, |o| img.encode(o)).map_err(bad)?;
    Ok(out)
}

/// `igtl-acquire`'s work on 640×480 frames: decoding into shared memory, sustained
/// throughput over localhost unpaced (`frames` frames), and latency at `rate_hz`.
pub fn igtl_bridge(names: &Names, frames: usize, rate_hz: f64) -> Result<IgtlMeasure> {
    use super::igtl_in::{Bridge, End, IgtlSource, Socket, BODY_LIMIT};
    use sonocal_igtl::Reader;
    let meta = crate::recording::DatasetMeta::paper_default();
    let src = IgtlSource::plus_server("");
    let pixels: Vec<u8> = (0..640 * 480).map(|i| (i % 251) as u8).collect();
    let node = ipc::node("sonocal-bench-igtl").map_err(ipc_err)?;

    // Decoding from memory.
    let mut decode_ns = Vec::new();
    for run in 0..5 {
        let leaf = Names::new(&format!("{}/decode{run}", names.prefix));
        let mut stream = Vec::new();
        for k in 0..IGTL_DECODE_MESSAGES {
            stream.extend(igtl_image(k as u32, 1_000_000 + k as u64, &pixels)?);
        }
        let mut bridge = Bridge::open(&meta, &src, &node, &leaf)?;
        let mut reader = Reader::new(&stream[..], BODY_LIMIT);
        let t = Instant::now();
        let _ = bridge.run(&mut reader, &mut |_| {});
        let ns = t.elapsed().as_nanos() as u64 / IGTL_DECODE_MESSAGES as u64;
        if bridge.counts.frames as usize != IGTL_DECODE_MESSAGES {
            return Err(Error::Invalid(format!(
                "the decode bench published {} of {IGTL_DECODE_MESSAGES} frames",
                bridge.counts.frames
            )));
        }
        decode_ns.push(ns);
    }
    decode_ns.sort_unstable();

    // Over localhost: a server thread writes the frames (unpaced, then paced), the bridge
    // reads them into shared memory, a subscriber thread takes them.
    let over_tcp = |leaf: &str, n: usize, rate: Option<f64>| -> Result<(f64, Vec<u64>, u64)> {
        let leaf = Names::new(&format!("{}/{leaf}", names.prefix));
        let listener = std::net::TcpListener::bind("127.0.0.1:0")
            .map_err(|e| Error::io("bench: localhost listener", e))?;
        let addr = listener
            .local_addr()
            .map_err(|e| Error::io("bench: localhost listener", e))?;
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<()>();
        let sub_names = leaf.clone();
        // (frame, wall clock when held) per frame received, frames lost, last arrival.
        type Received = (Vec<(u32, u64)>, u64, Instant);
        let receiver = std::thread::spawn(move || -> Result<Received> {
            let (mut lat, mut lost, mut last) = (Vec::with_capacity(n), 0u64, None::<u64>);
            let mut end = Instant::now();
            let limit = Duration::from_secs(60);
            take_frames(
                "sonocal-bench-igtl-sub",
                &sub_names,
                &ready_tx,
                limit,
                |h, now| {
                    lat.push((h.frame, now));
                    lost += last.map_or(h.sample, |l| h.sample.saturating_sub(l + 1));
                    last = Some(h.sample);
                    end = Instant::now();
                    lat.len() + (lost as usize) < n
                },
            )?;
            Ok((lat, lost, end))
        });
        let _ = ready_rx.recv_timeout(Duration::from_secs(10));
        let pixels = pixels.clone();
        let writer = std::thread::spawn(move || -> Result<(Instant, Vec<u64>)> {
            use std::io::Write;
            let (mut sock, _) = listener
                .accept()
                .map_err(|e| Error::io("bench: accepting", e))?;
            let _ = sock.set_nodelay(true);
            let start = Instant::now();
            let period = rate.map(|r| Duration::from_secs_f64(1.0 / r));
            // Each write's start (wall clock), by frame: the latency runs from there, not
            // from encoding the message (a server's own work).
            let mut written = Vec::with_capacity(n);
            for k in 0..n {
                if let Some(p) = period {
                    let due = start + p * k as u32;
                    if let Some(w) = due.checked_duration_since(Instant::now()) {
                        std::thread::sleep(w);
                    }
                }
                let m = igtl_image(k as u32, ipc::wall_ns(), &pixels)?;
                written.push(ipc::wall_ns());
                sock.write_all(&m)
                    .map_err(|e| Error::io("bench: writing to the bridge", e))?;
            }
            Ok((start, written))
        });
        let mut bridge = Bridge::open(&meta, &src, &node, &leaf)?;
        let sock = std::net::TcpStream::connect(addr)
            .map_err(|e| Error::io("bench: connecting to the server", e))?;
        let _ = sock.set_nodelay(true);
        let _ = sock.set_read_timeout(Some(Duration::from_millis(100)));
        let mut reader = Reader::new(
            Socket {
                sock: &sock,
                node: &node,
                silence: Duration::from_secs(5),
                last: Instant::now(),
                bytes: 0,
            },
            BODY_LIMIT,
        );
        let ended = bridge.run(&mut reader, &mut |_| {});
        let (start, written) = writer
            .join()
            .map_err(|_| Error::Invalid("the bench's server panicked".into()))??;
        let (got, lost, end) = receiver
            .join()
            .map_err(|_| Error::Invalid("the bench's subscriber panicked".into()))??;
        if let End::Lost(why) = ended {
            if why != "the server closed the connection" {
                return Err(Error::Invalid(format!(
                    "bench: the bridge's connection: {why}"
                )));
            }
        }
        let mut lat: Vec<u64> = got
            .iter()
            .filter_map(|&(f, at)| written.get(f as usize).map(|&w| at.saturating_sub(w)))
            .collect();
        lat.sort_unstable();
        let lost = (n as u64).saturating_sub(lat.len() as u64).max(lost);
        Ok((end.duration_since(start).as_secs_f64(), lat, lost))
    };
    let (seconds, got, lost) = over_tcp("throughput", frames, None)?;
    let (_, latency_ns, _) = over_tcp("latency", (rate_hz * 5.0) as usize, Some(rate_hz))?;
    Ok(IgtlMeasure {
        decode_ns,
        frames,
        seconds,
        received: got.len(),
        lost,
        latency_ns,
        rate_hz,
    })
}

/// What one `ResultServer::phase` call costs the engine (encoding both transforms and
/// handing them to every client), ns sorted, for `calls` phases at `rate_hz`: with no
/// client, with one that reads, and with one that reads beside one that has stopped
/// reading (dropped once its socket and queue fill; the calls must not wait for it) — and
/// then, beside that stalled one, unpaced until it is dropped. Each case: its name, the
/// sorted costs, and how many clients were dropped as slow.
pub type ResultServerCost = (&'static str, Vec<u64>, u64);

pub fn result_server_costs(calls: usize, rate_hz: f64) -> Result<Vec<ResultServerCost>> {
    use super::igtl_out::ResultServer;
    use std::net::TcpStream;
    let mut phase = sonocal_ipc::PhaseMsg {
        solved: 1,
        stop: 1,
        iterations: 40,
        theta_rad: 0.1,
        fitness: 0.2,
        ..sonocal_ipc::PhaseMsg::default()
    };
    for s in 0..2 {
        phase.image_to_breast[s] = [
            1.0, 0.0, 0.0, 10.0, 0.0, 1.0, 0.0, 20.0, 0.0, 0.0, 1.0, 30.0, 0.0, 0.0, 0.0, 1.0,
        ];
    }
    let period = Duration::from_secs_f64(1.0 / rate_hz.max(1.0));
    type Run = ((Vec<u64>, u64), (Vec<u64>, u64));
    let mut run = |readers: usize, stalled: bool| -> Result<Run> {
        let mut server = ResultServer::bind("127.0.0.1:0", std::sync::Arc::new(|_: &str| {}))?;
        let addr = server.local_addr();
        let connect = || TcpStream::connect(addr).map_err(|e| Error::io("bench: connecting", e));
        let _stalled = if stalled { Some(connect()?) } else { None };
        let drains: Vec<std::thread::JoinHandle<()>> = (0..readers)
            .map(|_| {
                connect().map(|s| {
                    std::thread::spawn(move || {
                        let _ = std::io::copy(&mut &s, &mut std::io::sink());
                    })
                })
            })
            .collect::<Result<_>>()?;
        let want = readers + usize::from(stalled);
        let until = Instant::now() + Duration::from_secs(10);
        while server.clients() < want && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(5));
        }
        let mut out = Vec::with_capacity(calls);
        let mut k = 0u32;
        let mut call = |server: &mut ResultServer| {
            phase.phase = k % 90;
            phase.cycle = k / 90;
            k += 1;
            let t = Instant::now();
            server.phase(&phase);
            t.elapsed().as_nanos() as u64
        };
        for _ in 0..calls {
            out.push(call(&mut server));
            std::thread::sleep(period);
        }
        let dropped = server.counts().dropped_slow;
        // Then, beside a stalled client, as fast as the engine can until it is dropped (its
        // socket buffers and queue full): what the calls cost while it fills and goes.
        let mut fill = Vec::new();
        if stalled && dropped == 0 {
            let until = Instant::now() + Duration::from_secs(20);
            while server.counts().dropped_slow == dropped && Instant::now() < until {
                fill.push(call(&mut server));
            }
        }
        let fill_dropped = server.counts().dropped_slow - dropped;
        drop(server);
        for d in drains {
            let _ = d.join();
        }
        out.sort_unstable();
        fill.sort_unstable();
        Ok(((out, dropped), (fill, fill_dropped)))
    };
    let mut cases = Vec::new();
    for (name, readers, stalled) in [
        ("no client", 0, false),
        ("one reading", 1, false),
        ("one reading + one stalled", 1, true),
    ] {
        let ((costs, dropped), (fill, fill_dropped)) = run(readers, stalled)?;
        cases.push((name, costs, dropped));
        if stalled {
            cases.push((
                "one reading + one stalled, unpaced until it is dropped",
                fill,
                fill_dropped,
            ));
        }
    }
    Ok(cases)
}
