//! Measurements of the transport for `sonocal bench`: iceoryx2's latency from `send` to a
//! waiting subscriber, and the machine's floor for waking a sleeping thread at all.

use std::time::{Duration, Instant};

use sonocal_ipc::{self as ipc, FrameHeader, Names};

use super::{io2, ipc_err};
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
        let node = ipc::node("sonocal-bench-sub").map_err(ipc_err)?;
        let frames = ipc::frames_service(&node, &sub_names).map_err(ipc_err)?;
        let wake = ipc::engine_wake(&node, &sub_names).map_err(ipc_err)?;
        let sub = frames
            .subscriber_builder()
            .create()
            .map_err(io2("subscriber"))?;
        let listener = ipc::listener(&wake).map_err(ipc_err)?;
        let _ = ready_tx.send(());
        let mut out = Vec::with_capacity(samples);
        let deadline = Instant::now() + Duration::from_secs(30);
        while out.len() < samples && Instant::now() < deadline {
            let _ = listener.timed_wait(|_| {}, Duration::from_millis(100));
            while let Some(s) = sub.receive().map_err(io2("receive"))? {
                let now = ipc::wall_ns();
                out.push(now.saturating_sub(s.user_header().published_ns));
            }
        }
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
