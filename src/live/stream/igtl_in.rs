//! `igtl-acquire`: an OpenIGTLink client of a PlusServer (or any server) feeding the live
//! stack (docs/igtl.md). IMAGE messages of one device become frames, their pixels read from
//! the socket straight into a loaned shared-memory sample; TRANSFORM messages of the probe
//! device become tracker samples. What cannot be used is dropped, counted and said once
//! with its reason; a server that goes away is reconnected with back-off.
//!
//! Uses `sonocal-igtl`, `sonocal-ipc` and the recording's geometry; `igtl_in/messages.rs`
//! handles the IMAGE and TRANSFORM messages, `igtl_in/tests.rs` feeds it bad streams.

use std::io::Read;
use std::net::{TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use nalgebra::{Matrix3, Rotation3, UnitQuaternion};
use sonocal_igtl::{meta_value, Meta, Reader};
use sonocal_ipc::{self as ipc, Names};

use super::waiting::{ipc_err, wait_or_stop, LINGER, STOPPING};
use crate::error::{Error, Result};
use crate::live::order::{FrameStamp, Order};
use crate::recording::DatasetMeta;

mod messages;

/// The largest body read: a 4096 × 4096 frame with headers and metadata to spare.
pub const BODY_LIMIT: u64 = ipc::MAX_FRAME_BYTES as u64 + (1 << 20);
/// First wait before reconnecting; doubled after each failed try up to [`BACKOFF_MAX`].
pub const BACKOFF_MIN: Duration = Duration::from_millis(100);
pub const BACKOFF_MAX: Duration = Duration::from_secs(2);
/// A spacing within this relative difference of `dataset.json`'s is the same (the
/// message carries float32).
pub const SPACING_TOLERANCE: f64 = 1e-4;
/// A TRANSFORM whose rotation part is further than this from orthonormal (any entry of
/// RᵀR − I) is not a pose.
pub const RIGID_TOLERANCE: f64 = 1e-4;

/// Where `igtl-acquire` connects and what it takes.
#[derive(Debug, Clone)]
pub struct IgtlSource {
    /// `HOST:PORT`.
    pub connect: String,
    /// The IMAGE device whose images are the frames (PlusServer's `Image_Reference`).
    pub image_device: String,
    /// The TRANSFORM device that is the probe's pose in the tracker (`ProbeToTracker`).
    pub probe_device: String,
    /// The sequence (curve, 1 or 2) of messages without `SonocalSequence` metadata.
    pub sequence: u32,
    /// Refuse images whose spacing is not `dataset.json`'s.
    pub check_spacing: bool,
    /// A connection on which nothing arrives for this long is given up and reconnected.
    pub silence: Duration,
    /// Stop when no connection carries a message for this long — none succeeds, or each
    /// is closed before its first message (None: keep trying until stopped).
    pub give_up: Option<Duration>,
}

impl IgtlSource {
    /// A PlusServer at `connect` with the command line's defaults: `Image_Reference`,
    /// `ProbeToTracker`, sequence 1, spacing checked, 5 s of silence, never giving up.
    pub fn plus_server(connect: &str) -> Self {
        IgtlSource {
            connect: connect.to_string(),
            image_device: "Image_Reference".into(),
            probe_device: "ProbeToTracker".into(),
            sequence: 1,
            check_spacing: true,
            silence: Duration::from_secs(5),
            give_up: None,
        }
    }
}

/// What the bridge did (printed at its end).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct BridgeCounts {
    pub connections: u64,
    /// Connections that ended (server gone, silent, or a stream that cannot be read on).
    pub disconnects: u64,
    /// Frames and tracker samples published.
    pub frames: u64,
    pub poses: u64,
    /// Bytes read from the server.
    pub bytes: u64,
    /// Messages dropped because their body's CRC is not the header's.
    pub crc_failures: u64,
    /// Messages that cannot be what they say (sizes, fields); some end the connection.
    pub malformed: u64,
    /// Messages of a type OpenIGTLink does not define.
    pub unknown_types: u64,
    /// Messages of other devices or types the bridge does not take (skipped by size).
    pub ignored: u64,
    /// Images refused for what they hold (scalar type, components, size, spacing).
    pub refused_images: u64,
    /// Transforms refused (not finite, not rigid).
    pub refused_poses: u64,
    /// Samples whose timestamp goes back before the previous one of their stream.
    pub backwards: u64,
    /// Samples that leapt ahead of their stream and that the next showed to be wild
    /// (published all the same: the engine drops them as wild too).
    pub wild: u64,
    /// Frames missing between two received ones (by their frame index).
    pub frames_missing: u64,
    /// Stopped because no connection succeeded for `give_up`.
    pub gave_up: bool,
}

/// What the bridge reports as it goes.
#[derive(Debug)]
pub enum BridgeEvent<'a> {
    Connected(&'a str),
    /// A try to connect failed; the next is after the back-off.
    ConnectFailed {
        error: String,
        retry_in: Duration,
    },
    /// A connection ended after `messages` messages.
    Disconnected {
        why: String,
        messages: u64,
    },
    /// No connection for `--give-up`: the bridge stops.
    GaveUp(String),
    /// A message dropped: `kind` names the counter, `count` its value now.
    Dropped {
        kind: &'static str,
        why: String,
        count: u64,
    },
}

/// OpenIGTLink's message types (protocol 3): what is not among them is unknown.
fn is_defined_type(t: &str) -> bool {
    const TYPES: [&str; 23] = [
        "BIND",
        "CAPABILITY",
        "COLORT",
        "COLORTABLE",
        "COMMAND",
        "IMAGE",
        "IMGMETA",
        "LBMETA",
        "NDARRAY",
        "POINT",
        "POLYDATA",
        "POSITION",
        "QTDATA",
        "QTRANS",
        "SENSOR",
        "STATUS",
        "STRING",
        "TDATA",
        "TRAJ",
        "TRAJECTORY",
        "TRANSFORM",
        "VIDEO",
        "VIDEOMETA",
    ];
    let base = ["GET_", "STT_", "STP_", "RTS_"]
        .iter()
        .find_map(|p| t.strip_prefix(p))
        .unwrap_or(t);
    TYPES.contains(&base)
}

/// The socket as the reader sees it: reads wait in slices so that a stop request (SIGINT,
/// SIGTERM) is seen, and a server silent past `silence` ends the connection.
pub(super) struct Socket<'a> {
    pub(super) sock: &'a TcpStream,
    pub(super) node: &'a ipc::iceoryx2::node::Node<ipc::Svc>,
    pub(super) silence: Duration,
    pub(super) last: Instant,
    pub(super) bytes: u64,
}

impl Read for Socket<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        use std::io::ErrorKind;
        loop {
            match (&*self.sock).read(buf) {
                Ok(n) => {
                    self.last = Instant::now();
                    self.bytes += n as u64;
                    return Ok(n);
                }
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                    if !wait_or_stop(self.node, Duration::ZERO) {
                        return Err(std::io::Error::other("stop requested"));
                    }
                    if self.last.elapsed() > self.silence {
                        return Err(std::io::Error::new(
                            ErrorKind::TimedOut,
                            format!(
                                "the server sent nothing for {:.1} s",
                                self.silence.as_secs_f64()
                            ),
                        ));
                    }
                }
                Err(e) => return Err(e),
            }
        }
    }
}

/// The bridge's state across connections: what was published last, the counters.
pub(super) struct Bridge<'a> {
    meta: &'a DatasetMeta,
    src: &'a IgtlSource,
    frame_pub: ipc::FramePublisher,
    pose_pub: ipc::PosePublisher,
    notifier: ipc::iceoryx2::port::notifier::Notifier<ipc::Svc>,
    pub(super) counts: BridgeCounts,
    /// Messages read (any type, any device).
    messages: u64,
    /// Each sequence's frames and tracker times in order (`crate::live::order`).
    frames: [Order<FrameStamp>; 2],
    poses: [Order<f64>; 2],
    frame_sample: u64,
    pose_sample: u64,
}

/// Why a connection ended.
pub(super) enum End {
    /// The process was asked to stop.
    Stop,
    /// The connection is given up for this reason (then reconnected).
    Lost(String),
}

/// A decoding error inside a body that was read (the stream is still in step): the
/// message is malformed, the connection goes on.
fn inside(e: sonocal_igtl::Error) -> sonocal_igtl::Error {
    match e {
        sonocal_igtl::Error::Truncated { .. } => sonocal_igtl::Error::Malformed(e.to_string()),
        e => e,
    }
}

/// A message's sequence: its `SonocalSequence` metadata, else the configured one.
fn sequence_of(md: &[Meta<'_>], default: u32) -> std::result::Result<u32, String> {
    match meta_value(md, "SonocalSequence") {
        None => Ok(default),
        Some(v) => match v.trim().parse::<u32>() {
            Ok(s @ (1 | 2)) => Ok(s),
            _ => Err(format!(
                "metadata SonocalSequence {:?}: 1 or 2",
                crate::error::cut(v, 20)
            )),
        },
    }
}

impl<'a> Bridge<'a> {
    /// The bridge's publishers on `names`' frames and poses services.
    pub(super) fn open(
        meta: &'a DatasetMeta,
        src: &'a IgtlSource,
        node: &ipc::iceoryx2::node::Node<ipc::Svc>,
        names: &Names,
    ) -> Result<Self> {
        let frames = ipc::frames_service(node, names).map_err(ipc_err)?;
        let poses = ipc::poses_service(node, names).map_err(ipc_err)?;
        let wake = ipc::engine_wake(node, names).map_err(ipc_err)?;
        let bytes = meta.image.width as usize * meta.image.height as usize;
        let frame_limit = FrameStamp {
            index: meta.frames_per_cycle.max(1),
            t: if meta.fps > 0.0 { 1.0 / meta.fps } else { 0.1 },
        };
        Ok(Bridge {
            meta,
            src,
            frame_pub: ipc::frame_publisher(&frames, bytes).map_err(ipc_err)?,
            pose_pub: ipc::pose_publisher(&poses).map_err(ipc_err)?,
            notifier: ipc::notifier(&wake).map_err(ipc_err)?,
            counts: BridgeCounts::default(),
            messages: 0,
            frames: [Order::new(frame_limit), Order::new(frame_limit)],
            poses: [
                Order::new(meta.max_pose_gap_s),
                Order::new(meta.max_pose_gap_s),
            ],
            frame_sample: 0,
            pose_sample: 0,
        })
    }

    fn drop_msg(&mut self, kind: &'static str, why: String, on: &mut dyn FnMut(BridgeEvent<'_>)) {
        let c = &mut self.counts;
        let count = match kind {
            "crc" => &mut c.crc_failures,
            "malformed" => &mut c.malformed,
            "unknown type" => &mut c.unknown_types,
            "image refused" => &mut c.refused_images,
            "pose refused" => &mut c.refused_poses,
            "backwards" => &mut c.backwards,
            "wild" => &mut c.wild,
            _ => &mut c.ignored,
        };
        *count += 1;
        let count = *count;
        on(BridgeEvent::Dropped { kind, why, count });
    }

    /// Reads messages until the connection ends.
    pub(super) fn run<R: Read>(
        &mut self,
        reader: &mut Reader<R>,
        on: &mut dyn FnMut(BridgeEvent<'_>),
    ) -> End {
        loop {
            let h = match reader.next_header() {
                Ok(Some(h)) => h,
                Ok(None) => return End::Lost("the server closed the connection".into()),
                Err(e) => return self.ended(e, on),
            };
            self.messages += 1;
            let r = match (
                h.type_name.as_str().as_ref(),
                h.device_name.as_str().as_ref(),
            ) {
                ("IMAGE", d) if d == self.src.image_device => self.image(reader, &h, on),
                ("TRANSFORM", d) if d == self.src.probe_device => self.transform(reader, &h, on),
                (t, d) => {
                    let (t, d) = (t.to_string(), d.to_string());
                    if is_defined_type(&t) {
                        self.counts.ignored += 1;
                    } else {
                        let why = format!(
                            "{:?} from {:?}",
                            crate::error::cut(&t, 12),
                            crate::error::cut(&d, 20)
                        );
                        self.drop_msg("unknown type", why, on);
                    }
                    reader.skip_body()
                }
            };
            if let Err(e) = r {
                match e {
                    sonocal_igtl::Error::Crc { .. } => self.drop_msg("crc", e.to_string(), on),
                    sonocal_igtl::Error::Malformed(m) => self.drop_msg("malformed", m, on),
                    e => return self.ended(e, on),
                }
            }
        }
    }

    /// A read error that ends the connection (counted as malformed when the stream lied).
    fn ended(&mut self, e: sonocal_igtl::Error, on: &mut dyn FnMut(BridgeEvent<'_>)) -> End {
        use std::sync::atomic::Ordering;
        if STOPPING.load(Ordering::Relaxed) {
            return End::Stop;
        }
        match e {
            sonocal_igtl::Error::TooLarge { .. } => {
                let why = format!("{e}: the stream cannot be followed, connection reset");
                self.drop_msg("malformed", why.clone(), on);
                End::Lost(why)
            }
            sonocal_igtl::Error::Truncated { what, .. } => {
                End::Lost(format!("the stream ended inside a message's {what}"))
            }
            e => End::Lost(e.to_string()),
        }
    }
}

/// A rigid 4 × 4 (rows) as the NDI quaternion `(w, x, y, z)` and translation; refused when
/// not finite, not a rotation, or not affine.
pub fn pose_of(m: &[[f64; 4]; 4]) -> std::result::Result<([f64; 4], [f64; 3]), String> {
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return Err("TRANSFORM with a non-finite entry".into());
    }
    let r = Matrix3::from_fn(|i, j| m[i][j]);
    let off = (r.transpose() * r - Matrix3::identity()).abs().max();
    if off > RIGID_TOLERANCE || r.determinant() <= 0.0 {
        return Err(format!(
            "TRANSFORM is not rigid (RᵀR − I up to {off:.2e}, det {:.4}): not a pose",
            r.determinant()
        ));
    }
    let rot = Rotation3::from_matrix_eps(&r, 1e-15, 64, Rotation3::identity());
    let q = UnitQuaternion::from_rotation_matrix(&rot);
    Ok(([q.w, q.i, q.j, q.k], [m[0][3], m[1][3], m[2][3]]))
}

/// Connects to `src.connect` and publishes what arrives on `names`' frames and poses
/// services until SIGINT/SIGTERM (or `give_up`), reconnecting with back-off.
pub fn igtl_acquire(
    meta: &DatasetMeta,
    names: &Names,
    src: &IgtlSource,
    on: &mut dyn FnMut(BridgeEvent<'_>),
) -> Result<BridgeCounts> {
    if !matches!(src.sequence, 1 | 2) {
        return Err(Error::Invalid(format!(
            "--sequence {}: 1 or 2",
            src.sequence
        )));
    }
    for (what, d) in [
        ("--image-device", &src.image_device),
        ("--probe-device", &src.probe_device),
    ] {
        sonocal_igtl::Name::<20>::new(d).map_err(|e| Error::Invalid(format!("{what}: {e}")))?;
    }
    let node = ipc::node("sonocal-igtl-acquire").map_err(ipc_err)?;
    let mut bridge = Bridge::open(meta, src, &node, names)?;
    let mut backoff = BACKOFF_MIN;
    let mut since = Instant::now();
    loop {
        if !wait_or_stop(&node, Duration::ZERO) {
            break;
        }
        let sock = src
            .connect
            .to_socket_addrs()
            .map_err(|e| e.to_string())
            .and_then(|mut a| a.next().ok_or_else(|| "no address".to_string()))
            .and_then(|a| {
                TcpStream::connect_timeout(&a, Duration::from_secs(2)).map_err(|e| e.to_string())
            });
        let sock = match sock {
            Ok(s) => s,
            Err(error) => {
                if src.give_up.is_some_and(|g| since.elapsed() >= g) {
                    bridge.counts.gave_up = true;
                    on(BridgeEvent::GaveUp(format!(
                        "--connect {}: {error}; no message for {:.1} s",
                        src.connect,
                        since.elapsed().as_secs_f64()
                    )));
                    break;
                }
                on(BridgeEvent::ConnectFailed {
                    error,
                    retry_in: backoff,
                });
                if !wait_or_stop(&node, backoff) {
                    break;
                }
                backoff = (backoff * 2).min(BACKOFF_MAX);
                continue;
            }
        };
        let _ = sock.set_nodelay(true);
        let _ = sock.set_read_timeout(Some(Duration::from_millis(100)));
        bridge.counts.connections += 1;
        on(BridgeEvent::Connected(&src.connect));
        let mut reader = Reader::new(
            Socket {
                sock: &sock,
                node: &node,
                silence: src.silence,
                last: Instant::now(),
                bytes: 0,
            },
            BODY_LIMIT,
        );
        let before = bridge.messages;
        let end = bridge.run(&mut reader, on);
        bridge.counts.bytes += reader.get_ref().bytes;
        let _ = sock.shutdown(std::net::Shutdown::Both);
        // Only a connection that carried something counts as one for `give_up`.
        if bridge.messages > before {
            since = Instant::now();
        }
        match end {
            End::Stop => break,
            End::Lost(why) => {
                bridge.counts.disconnects += 1;
                let messages = bridge.messages - before;
                on(BridgeEvent::Disconnected {
                    why: why.clone(),
                    messages,
                });
                if src.give_up.is_some_and(|g| since.elapsed() >= g) {
                    bridge.counts.gave_up = true;
                    on(BridgeEvent::GaveUp(format!(
                        "--connect {}: {why}; no message for {:.1} s",
                        src.connect,
                        since.elapsed().as_secs_f64()
                    )));
                    break;
                }
                // A connection that carried something starts the back-off again; one that
                // the server closed at once doubles it (no busy loop against a server
                // that accepts and hangs up).
                backoff = if messages > 0 {
                    BACKOFF_MIN
                } else {
                    (backoff * 2).min(BACKOFF_MAX)
                };
                if !wait_or_stop(&node, backoff) {
                    break;
                }
            }
        }
    }
    // Samples live in this publisher's memory until taken: stay a moment for the last.
    let _ = wait_or_stop(&node, LINGER);
    Ok(bridge.counts)
}

#[cfg(test)]
mod tests;
