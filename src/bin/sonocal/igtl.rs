//! The OpenIGTLink commands (docs/igtl.md): `igtl-replay` serves a dataset or sequence file
//! as PlusServer serves a tracked probe (each frame an IMAGE, each tracker sample a
//! TRANSFORM, at the dataset's timestamps); `igtl-acquire` is a client of such a server
//! feeding the live stack.

use std::io::Write;
use std::net::TcpListener;
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;
use sonocal::live::stream::Rate;
use sonocal_igtl::{encode_message, timestamp_from_secs, Envelope, Image, Meta, Name, Transform};

/// What `igtl-replay` was asked for.
pub(super) struct Replay<'a> {
    pub input: &'a Path,
    pub meta: Option<&'a Path>,
    pub listen: &'a str,
    pub rate: Rate,
    pub image_device: &'a str,
    pub probe_device: &'a str,
    pub version: u16,
}

/// An ASCII metadata entry.
fn ascii<'a>(key: &'a str, value: &'a str) -> Meta<'a> {
    Meta {
        key: key.as_bytes(),
        encoding: 3,
        value: value.as_bytes(),
    }
}

/// One message of the replay, in time order within its sequence.
enum Event {
    Pose(usize),
    Frame(usize),
}

/// How long `igtl-replay` waits on a client that reads nothing before dropping it.
pub(super) const REPLAY_WRITE_TIMEOUT: Duration = Duration::from_secs(5);

/// `PORT` alone is 127.0.0.1:PORT (this machine only); `HOST:PORT` as given.
pub(super) fn listen_addr(s: &str) -> String {
    if s.parse::<u16>().is_ok() {
        format!("127.0.0.1:{s}")
    } else {
        s.to_string()
    }
}

pub(super) fn cmd_igtl_replay(r: &Replay<'_>) -> anyhow::Result<()> {
    let image_device = Name::<20>::new(r.image_device).context("--image-device")?;
    let probe_device = Name::<20>::new(r.probe_device).context("--probe-device")?;
    let (image_type, transform_type) = (Name::<12>::new("IMAGE")?, Name::<12>::new("TRANSFORM")?);
    let ds = super::read_input(r.input, r.meta)?;
    for w in &ds.warnings {
        eprintln!("warning: {w}");
    }
    let addr = listen_addr(r.listen);
    let listener = TcpListener::bind(&addr).with_context(|| format!("--listen {addr}"))?;
    let local = listener.local_addr()?;
    eprintln!("igtl-replay: listening on {local}");
    let (mut sock, peer) = listener.accept().context("accepting a client")?;
    sock.set_nodelay(true)?;
    // A client that stops reading is dropped after this long, not waited on for ever.
    sock.set_write_timeout(Some(REPLAY_WRITE_TIMEOUT))?;
    eprintln!("igtl-replay: client {peer}");
    let g = &ds.meta.image;
    let (w, h) = (g.width as u16, g.height as u16);
    let [ku, kv] = g.mm_per_px.map(|k| k as f32);
    let mut buf = Vec::new();
    let (mut images, mut transforms) = (0usize, 0usize);
    let start = Instant::now();
    // The sequences one after the other, as the two curves were scanned; each paced from
    // its own first event.
    let mut offset_s = 0.0;
    for seq in [1u8, 2] {
        let poses = &ds.poses[seq as usize - 1];
        let frames: Vec<usize> = (0..ds.frames.len())
            .filter(|&i| ds.frames[i].sequence == seq)
            .collect();
        let mut events: Vec<(f64, Event)> = poses
            .iter()
            .enumerate()
            .map(|(i, p)| (p.timestamp_s, Event::Pose(i)))
            .chain(
                frames
                    .iter()
                    .map(|&i| (ds.frames[i].timestamp_s, Event::Frame(i))),
            )
            .collect();
        events.sort_by(|a, b| a.0.total_cmp(&b.0));
        let Some(t0) = events.first().map(|e| e.0) else {
            continue;
        };
        let seq_text = seq.to_string();
        for (t, ev) in &events {
            if let Rate::Real(speed) = r.rate {
                let due = Duration::from_secs_f64(((offset_s + t - t0) / speed).max(0.0));
                if let Some(wait) = due.checked_sub(start.elapsed()) {
                    std::thread::sleep(wait);
                }
            }
            buf.clear();
            match ev {
                Event::Pose(i) => {
                    let m = poses[*i].pose.matrix();
                    let rows = std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]));
                    let meta = [ascii("SonocalSequence", &seq_text)];
                    let env = Envelope {
                        version: r.version,
                        type_name: transform_type,
                        device_name: probe_device,
                        timestamp: timestamp_from_secs(*t),
                        msg_id: transforms as u32,
                        metadata: (r.version >= 2).then_some(&meta[..]),
                    };
                    encode_message(&mut buf, &env, |o| Transform::from_rows(&rows).encode(o))?;
                    transforms += 1;
                }
                Event::Frame(i) => {
                    let f = &ds.frames[*i];
                    let img = sonocal::io::dataset::load_frame(&ds, f)?;
                    let frame_text = f.frame.to_string();
                    let meta = [
                        ascii("SonocalSequence", &seq_text),
                        ascii("SonocalFrame", &frame_text),
                    ];
                    // The image's own frame: i along u, j along v, pixel (0, 0) at the
                    // origin (so the centre is half the image away).
                    let centre = [
                        (w as f32 - 1.0) / 2.0 * ku,
                        (h as f32 - 1.0) / 2.0 * kv,
                        0.0,
                    ];
                    let msg = Image::grey8(w, h, [ku, kv], centre, &img.data);
                    let env = Envelope {
                        version: r.version,
                        type_name: image_type,
                        device_name: image_device,
                        timestamp: timestamp_from_secs(*t),
                        msg_id: images as u32,
                        metadata: (r.version >= 2).then_some(&meta[..]),
                    };
                    encode_message(&mut buf, &env, |o| msg.encode(o))?;
                    images += 1;
                }
            }
            if let Err(e) = sock.write_all(&buf) {
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) {
                    anyhow::bail!(
                        "client {peer} read nothing for {} s: dropped after {images} images and {transforms} transforms",
                        REPLAY_WRITE_TIMEOUT.as_secs()
                    );
                }
                anyhow::bail!(
                    "client {peer}: {e} after {images} images and {transforms} transforms"
                );
            }
        }
        offset_s += events.last().map_or(0.0, |e| e.0) - t0;
    }
    sock.flush()?;
    println!(
        "igtl-replay: sent {images} IMAGE ({}) and {transforms} TRANSFORM ({}) to {peer}",
        r.image_device, r.probe_device
    );
    Ok(())
}

/// `igtl-acquire`: until SIGINT/SIGTERM (or `--give-up`), then the counts.
pub(super) fn cmd_igtl_acquire(
    meta: &Path,
    service: &str,
    src: sonocal::live::stream::IgtlSource,
) -> anyhow::Result<()> {
    use sonocal::live::stream::{igtl_acquire, BridgeEvent, Console};
    let meta = super::read_meta_said(meta)?;
    // Said through the console: a terminal nobody reads never stalls the bridge.
    let console = Console::stderr();
    let names = sonocal::stream_names(service);
    console.line(format!(
        "igtl-acquire: {} ({} → frames, {} → tracker) to {service}/frames and {service}/poses",
        src.connect, src.image_device, src.probe_device
    ));
    let mut gave_up = None;
    let counts = igtl_acquire(&meta, &names, &src, &mut |e| match e {
        BridgeEvent::Connected(a) => console.line(format!("igtl-acquire: connected to {a}")),
        BridgeEvent::ConnectFailed { error, retry_in } => console.event(
            "igtl-acquire",
            format!("{error}; again in {:.1} s", retry_in.as_secs_f64()),
        ),
        BridgeEvent::Disconnected { why, messages } => console.event(
            "igtl-acquire",
            format!("disconnected after {messages} messages: {why}"),
        ),
        BridgeEvent::GaveUp(why) => gave_up = Some(why),
        // Each kind said at its 1st, 10th, 100th, … time: a stream of one fault does not
        // flood the terminal, and the counts at the end say how many.
        BridgeEvent::Dropped { kind, why, count } => {
            if said_now(count) {
                console.line(format!(
                    "igtl-acquire: dropped ({kind}, {count} so far): {why}"
                ));
            }
        }
    });
    let counts = match counts {
        Ok(c) => c,
        Err(e) => {
            console.line(format!("error: {e}"));
            console.finish(Duration::from_secs(2));
            anyhow::bail!(super::ALREADY_SAID);
        }
    };
    console.line(format!(
        "igtl-acquire: {} frames and {} tracker samples published; {} connections, {} disconnects; {} CRC failures, {} malformed, {} of unknown types, {} ignored, {} images and {} poses refused, {} backwards, {} wild, {} frames missing",
        counts.frames, counts.poses, counts.connections, counts.disconnects, counts.crc_failures,
        counts.malformed, counts.unknown_types, counts.ignored, counts.refused_images,
        counts.refused_poses, counts.backwards, counts.wild, counts.frames_missing
    ));
    if let Some(why) = gave_up {
        console.line(format!("error: {why}"));
        console.finish(Duration::from_secs(2));
        anyhow::bail!(super::ALREADY_SAID);
    }
    console.finish(Duration::from_secs(2));
    Ok(())
}

/// Whether the `count`th of a kind of fault is said: the 1st, 10th, 100th, …
fn said_now(count: u64) -> bool {
    let mut v = count;
    while v >= 10 && v % 10 == 0 {
        v /= 10;
    }
    v == 1
}
