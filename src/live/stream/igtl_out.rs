//! `serve --igtl-listen`: the engine's results as an OpenIGTLink server that 3D Slicer
//! (OpenIGTLinkIF) or any client connects to (docs/igtl.md). Per solved phase a TRANSFORM per
//! curve (`ImageToBreast_C1`, `ImageToBreast_C2`), per cycle a STATUS and a STRING, all in
//! header version 2 with the phase's numbers as metadata. Each client has its own writer
//! thread and a bounded queue; the engine only encodes once and hands every client a
//! shared buffer, so a client that stops reading fills its queue and is dropped — the
//! engine never waits on a socket. A client that closes is reaped within
//! [`REAP_INTERVAL`] (its thread ends, its descriptors are closed) whether or not a
//! result is sent meanwhile; at most [`MAX_CLIENTS`] are served at once and the rest are
//! told so (a STATUS) and closed, so clients cannot take the descriptors and threads the
//! engine needs.

use std::io::Write;
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use sonocal_igtl::{
    encode_message, timestamp_from_nanos, Envelope, Meta, Name, Status, StringMsg, Transform,
};
use sonocal_ipc::{CycleMsg, PhaseMsg, STOP_NAMES};

use crate::error::{Error, Result};

/// Messages a client may have waiting before it counts as not reading and is dropped
/// (two cycles of transforms).
pub const CLIENT_QUEUE: usize = 400;
/// Clients served at once; a client beyond is sent a STATUS (Busy) and closed.
pub const MAX_CLIENTS: usize = 16;
/// How often each client's writer looks whether its client has closed.
pub const REAP_INTERVAL: Duration = Duration::from_millis(50);
/// The device names of the results.
pub const PHASE_DEVICES: [&str; 2] = ["ImageToBreast_C1", "ImageToBreast_C2"];
pub const CYCLE_DEVICE: &str = "SonocalCycle";

/// What the result server did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ResultServerCounts {
    pub clients: u64,
    /// Turned away: [`MAX_CLIENTS`] were connected already.
    pub refused: u64,
    /// Dropped because their queue filled (they stopped reading).
    pub dropped_slow: u64,
    /// Gone on their own (closed, reset).
    pub closed: u64,
    /// Messages handed to clients.
    pub messages: u64,
}

#[derive(Debug)]
struct Client {
    id: u64,
    peer: SocketAddr,
    tx: SyncSender<Arc<Vec<u8>>>,
    /// To shut the socket from the engine's side (a writer blocked on a full socket
    /// returns).
    sock: TcpStream,
    /// Set once the writer is started (it may end, and remove its client, before).
    writer: Option<JoinHandle<()>>,
}

type Log = Arc<dyn Fn(&str) + Send + Sync>;
type Clients = Arc<Mutex<Vec<Client>>>;
type Counts = Arc<Mutex<ResultServerCounts>>;

/// The OpenIGTLink server of `serve --igtl-listen`.
pub struct ResultServer {
    local: SocketAddr,
    clients: Arc<Mutex<Vec<Client>>>,
    stop: Arc<AtomicBool>,
    accept: Option<JoinHandle<()>>,
    counts: Arc<Mutex<ResultServerCounts>>,
    msg_id: u32,
    buf: Vec<u8>,
    log: Log,
    /// Messages handed out (only the engine thread counts them: no lock per message).
    sent: u64,
}

impl std::fmt::Debug for ResultServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ResultServer")
            .field("local", &self.local)
            .finish_non_exhaustive()
    }
}

fn ascii<'a>(key: &'a str, value: &'a str) -> Meta<'a> {
    Meta {
        key: key.as_bytes(),
        encoding: 3,
        value: value.as_bytes(),
    }
}

impl ResultServer {
    /// Listens on `addr` (`HOST:PORT`; port 0 takes a free one, see [`Self::local_addr`]);
    /// `log` hears clients come and go.
    pub fn bind(addr: &str, log: Log) -> Result<Self> {
        let listener = TcpListener::bind(addr)
            .map_err(|e| Error::Invalid(format!("--igtl-listen {addr}: {e}")))?;
        let local = listener
            .local_addr()
            .map_err(|e| Error::Invalid(format!("--igtl-listen {addr}: {e}")))?;
        let clients: Arc<Mutex<Vec<Client>>> = Arc::default();
        let counts: Arc<Mutex<ResultServerCounts>> = Arc::default();
        let stop = Arc::new(AtomicBool::new(false));
        let accept = {
            let (clients, counts, stop, log) =
                (clients.clone(), counts.clone(), stop.clone(), log.clone());
            std::thread::Builder::new()
                .name("igtl-accept".into())
                .spawn(move || accept_loop(listener, clients, counts, stop, log))
                .map_err(|e| Error::Invalid(format!("starting the OpenIGTLink server: {e}")))?
        };
        Ok(ResultServer {
            local,
            clients,
            stop,
            accept: Some(accept),
            counts,
            msg_id: 0,
            buf: Vec::new(),
            log,
            sent: 0,
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    pub fn counts(&self) -> ResultServerCounts {
        let mut c = self.counts.lock().map(|c| *c).unwrap_or_default();
        c.messages = self.sent;
        c
    }

    /// Clients connected now.
    pub fn clients(&self) -> usize {
        self.clients.lock().map(|c| c.len()).unwrap_or(0)
    }

    /// Hands the message in `self.buf` to every client; drops those whose queue is full.
    fn broadcast(&mut self) {
        let msg = Arc::new(std::mem::take(&mut self.buf));
        let Ok(mut clients) = self.clients.lock() else {
            return;
        };
        let mut k = 0;
        while k < clients.len() {
            match clients[k].tx.try_send(msg.clone()) {
                Ok(()) => {
                    self.sent += 1;
                    k += 1;
                }
                Err(e) => {
                    let c = clients.swap_remove(k);
                    let _ = c.sock.shutdown(Shutdown::Both);
                    let slow = matches!(e, TrySendError::Full(_));
                    if let Ok(mut n) = self.counts.lock() {
                        if slow {
                            n.dropped_slow += 1;
                        } else {
                            n.closed += 1;
                        }
                    }
                    (self.log)(&if slow {
                        format!(
                            "igtl: client {} dropped: {CLIENT_QUEUE} messages unread",
                            c.peer
                        )
                    } else {
                        format!("igtl: client {} gone", c.peer)
                    });
                    // The writer ends now that its socket is shut; not joined here, so
                    // the engine never waits on it.
                    drop(c.writer);
                }
            }
        }
        drop(clients);
        // The buffer comes back when no client holds it (the common case: none connected).
        self.buf = Arc::try_unwrap(msg).unwrap_or_default();
        self.buf.clear();
    }

    /// A solved phase's transforms, one per curve: `T_I^M` (image pixel (u, v) → breast,
    /// mm, the pixel spacing in its columns) with the phase's numbers as metadata. An
    /// unsolved phase sends nothing.
    pub fn phase(&mut self, m: &PhaseMsg) {
        if m.solved == 0 {
            return;
        }
        let (cycle, phase) = (m.cycle.to_string(), m.phase.to_string());
        let (fitness, theta) = (
            format!("{:e}", m.fitness),
            format!("{}", m.theta_rad.to_degrees()),
        );
        let stop = STOP_NAMES.get(m.stop as usize).copied().unwrap_or("?");
        let iterations = m.iterations.to_string();
        let latency = format!("{}", m.latency_ns as f64 * 1e-6);
        let meta = [
            ascii("SonocalCycle", &cycle),
            ascii("SonocalPhase", &phase),
            ascii("SonocalFitness", &fitness),
            ascii("SonocalThetaDeg", &theta),
            ascii("SonocalStop", stop),
            ascii("SonocalIterations", &iterations),
            ascii("SonocalLatencyMs", &latency),
        ];
        for (s, device) in PHASE_DEVICES.iter().enumerate() {
            let t = &m.image_to_breast[s];
            if t.iter().any(|v| !v.is_finite()) {
                continue;
            }
            let rows = std::array::from_fn(|r| std::array::from_fn(|c| t[r * 4 + c]));
            self.send(device, "TRANSFORM", m.published_ns, &meta, |o| {
                Transform::from_rows(&rows).encode(o);
                Ok(())
            });
        }
    }

    /// A cycle's evaluation: a STATUS (OK when every phase was solved) with a line for a
    /// person, and a STRING holding the same numbers as JSON.
    pub fn cycle(&mut self, c: &CycleMsg, frames_per_cycle: u32, published_ns: u64) {
        let num = |v: f64| {
            if v.is_finite() {
                serde_json::json!(v)
            } else {
                serde_json::Value::Null
            }
        };
        let json = serde_json::json!({
            "cycle": c.cycle,
            "solved": c.solved,
            "frames_per_cycle": frames_per_cycle,
            "leave_one_phase_out": {"cr_mm": num(c.lopo_cr_mm), "tre_mm": num(c.lopo_tre_mm)},
            "cross_cycle": {"cr_mm": num(c.cross_cr_mm), "tre_mm": num(c.cross_tre_mm)},
            "offset_mm": num(c.offset_mm),
            "lag_s": num(c.lag_s),
            "frames": c.frames,
            "frames_dropped": c.frames_dropped,
            "rejected": c.rejected,
        })
        .to_string();
        let line = format!(
            "cycle {}: {} of {frames_per_cycle} phases solved; LOPO CR {:.3} TRE {:.3} mm; cross-cycle CR {:.3} TRE {:.3} mm",
            c.cycle, c.solved, c.lopo_cr_mm, c.lopo_tre_mm, c.cross_cr_mm, c.cross_tre_mm
        );
        let (cycle, solved) = (c.cycle.to_string(), c.solved.to_string());
        let vals =
            [c.lopo_cr_mm, c.lopo_tre_mm, c.cross_cr_mm, c.cross_tre_mm].map(|v| format!("{v}"));
        let meta = [
            ascii("SonocalCycle", &cycle),
            ascii("SonocalSolved", &solved),
            ascii("SonocalLopoCrMm", &vals[0]),
            ascii("SonocalLopoTreMm", &vals[1]),
            ascii("SonocalCrossCrMm", &vals[2]),
            ascii("SonocalCrossTreMm", &vals[3]),
        ];
        let ok = c.solved == frames_per_cycle;
        self.send(CYCLE_DEVICE, "STATUS", published_ns, &meta, |o| {
            let error_name = Name::new(if ok { "" } else { "PhasesUnsolved" })?;
            Status {
                code: if ok { 1 } else { 2 },
                subcode: (frames_per_cycle - c.solved.min(frames_per_cycle)) as i64,
                error_name,
                message: line.as_bytes(),
            }
            .encode(o);
            Ok(())
        });
        self.send(CYCLE_DEVICE, "STRING", published_ns, &meta, |o| {
            StringMsg {
                encoding: 3,
                text: json.as_bytes(),
            }
            .encode(o)
        });
    }

    fn send(
        &mut self,
        device: &str,
        type_name: &str,
        published_ns: u64,
        meta: &[Meta<'_>],
        content: impl FnOnce(&mut Vec<u8>) -> sonocal_igtl::Result<()>,
    ) {
        let (Ok(device_name), Ok(type_name)) = (Name::new(device), Name::new(type_name)) else {
            return;
        };
        let env = Envelope {
            version: 2,
            type_name,
            device_name,
            timestamp: timestamp_from_nanos(published_ns),
            msg_id: self.msg_id,
            metadata: Some(meta),
        };
        self.msg_id = self.msg_id.wrapping_add(1);
        self.buf.clear();
        let mut failed = None;
        let r = encode_message(&mut self.buf, &env, |o| {
            if let Err(e) = content(o) {
                failed = Some(e);
            }
        });
        if let Some(e) = failed.or(r.err()) {
            (self.log)(&format!("igtl: {type_name:?} {device} not sent: {e}"));
            return;
        }
        self.broadcast();
    }
}

impl Drop for ResultServer {
    /// Stops accepting, shuts every client and waits for the threads (each ends at once:
    /// its socket is shut).
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // The accept loop waits in accept(): a connection of our own wakes it.
        let mut wake = self.local;
        if wake.ip().is_unspecified() {
            wake.set_ip(match wake {
                SocketAddr::V4(_) => std::net::Ipv4Addr::LOCALHOST.into(),
                SocketAddr::V6(_) => std::net::Ipv6Addr::LOCALHOST.into(),
            });
        }
        let _ = TcpStream::connect_timeout(&wake, Duration::from_secs(1));
        if let Some(a) = self.accept.take() {
            let _ = a.join();
        }
        let clients = self
            .clients
            .lock()
            .map(|mut c| std::mem::take(&mut *c))
            .unwrap_or_default();
        // What is queued goes out first (closing a queue ends its writer after it), for
        // up to a second; then the sockets are shut.
        let until = std::time::Instant::now() + Duration::from_secs(1);
        let mut left = Vec::new();
        for c in clients {
            drop(c.tx);
            left.push((c.sock, c.writer));
        }
        while left
            .iter()
            .any(|(_, w)| w.as_ref().is_some_and(|w| !w.is_finished()))
            && std::time::Instant::now() < until
        {
            std::thread::sleep(Duration::from_millis(10));
        }
        for (sock, writer) in left {
            let _ = sock.shutdown(Shutdown::Both);
            if let Some(w) = writer {
                let _ = w.join();
            }
        }
    }
}

fn accept_loop(
    listener: TcpListener,
    clients: Clients,
    counts: Counts,
    stop: Arc<AtomicBool>,
    log: Log,
) {
    let mut next_id = 0u64;
    loop {
        let accepted = listener.accept();
        if stop.load(Ordering::Relaxed) {
            return;
        }
        match accepted {
            Ok((sock, peer)) => {
                let full = clients.lock().map_or(true, |c| c.len() >= MAX_CLIENTS);
                if full {
                    refuse(sock);
                    if let Ok(mut n) = counts.lock() {
                        n.refused += 1;
                    }
                    log(&format!(
                        "igtl: client {peer} refused: {MAX_CLIENTS} clients are connected already"
                    ));
                    continue;
                }
                next_id += 1;
                match start_client(sock, peer, next_id, &clients, &counts, &log) {
                    Ok(()) => {
                        if let Ok(mut n) = counts.lock() {
                            n.clients += 1;
                        }
                        log(&format!("igtl: client {peer} connected"));
                    }
                    Err(e) => log(&format!("igtl: client {peer} not served: {e}")),
                }
            }
            Err(e) => {
                // Out of descriptors, say: said (the console counts repeats), and tried
                // again once clients have gone.
                log(&format!("igtl: accepting a client: {e}"));
                std::thread::sleep(Duration::from_millis(200));
            }
        }
    }
}

/// Serves a client: it is listed, then its writer thread sends what the engine hands it,
/// in order; between messages the writer looks every [`REAP_INTERVAL`] whether its
/// client has closed, and when it has (or a write fails) it removes the client from the
/// list and ends, closing the socket.
fn start_client(
    sock: TcpStream,
    peer: SocketAddr,
    id: u64,
    clients: &Clients,
    counts: &Counts,
    log: &Log,
) -> std::io::Result<()> {
    sock.set_nonblocking(false)?;
    let _ = sock.set_nodelay(true);
    // A client that stops reading must not hold the writer (and the exit) for ever once
    // its queue is drained at the end.
    sock.set_write_timeout(Some(Duration::from_secs(5)))?;
    // Reads only look whether the client closed: they never wait.
    sock.set_read_timeout(Some(Duration::from_micros(1)))?;
    let shut = sock.try_clone()?;
    let (tx, rx) = sync_channel::<Arc<Vec<u8>>>(CLIENT_QUEUE);
    if let Ok(mut c) = clients.lock() {
        c.push(Client {
            id,
            peer,
            tx,
            sock: shut,
            writer: None,
        });
    }
    let (list, n, say) = (clients.clone(), counts.clone(), log.clone());
    let writer = std::thread::Builder::new()
        .name("igtl-client".into())
        .spawn(move || {
            let mut sock = sock;
            loop {
                match rx.recv_timeout(REAP_INTERVAL) {
                    Ok(m) => {
                        if sock.write_all(&m).is_err() {
                            break;
                        }
                    }
                    Err(RecvTimeoutError::Timeout) => {
                        if closed(&mut sock) {
                            break;
                        }
                    }
                    Err(RecvTimeoutError::Disconnected) => return,
                }
            }
            // Gone: off the list (unless the engine dropped it meanwhile), counted, said.
            let me = list.lock().ok().and_then(|mut c| {
                let i = c.iter().position(|c| c.id == id)?;
                Some(c.swap_remove(i))
            });
            if me.is_some() {
                if let Ok(mut n) = n.lock() {
                    n.closed += 1;
                }
                say(&format!("igtl: client {peer} gone"));
            }
        });
    let writer = match writer {
        Ok(w) => w,
        Err(e) => {
            if let Ok(mut c) = clients.lock() {
                c.retain(|c| c.id != id);
            }
            return Err(e);
        }
    };
    if let Ok(mut c) = clients.lock() {
        if let Some(me) = c.iter_mut().find(|c| c.id == id) {
            me.writer = Some(writer);
        }
    }
    Ok(())
}

/// Whether the client has closed its side (what it sends is read and ignored).
fn closed(sock: &mut TcpStream) -> bool {
    use std::io::{ErrorKind, Read};
    let mut buf = [0u8; 4096];
    match sock.read(&mut buf) {
        Ok(0) => true,
        Ok(_) => false,
        Err(e) => !matches!(
            e.kind(),
            ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
        ),
    }
}

/// Tells a client beyond [`MAX_CLIENTS`] why it is not served (a STATUS, Busy) and
/// closes it; a client that does not take it within 100 ms is closed anyway.
fn refuse(mut sock: TcpStream) {
    let _ = sock.set_nonblocking(false);
    let _ = sock.set_write_timeout(Some(Duration::from_millis(100)));
    let text = format!("sonocal serves at most {MAX_CLIENTS} OpenIGTLink clients at once");
    let mut buf = Vec::new();
    let (Ok(type_name), Ok(device_name), Ok(error_name)) = (
        Name::new("STATUS"),
        Name::new(CYCLE_DEVICE),
        Name::new("TooManyClients"),
    ) else {
        return;
    };
    let env = Envelope {
        version: 2,
        type_name,
        device_name,
        timestamp: timestamp_from_nanos(sonocal_ipc::wall_ns()),
        msg_id: 0,
        metadata: Some(&[]),
    };
    let ok = encode_message(&mut buf, &env, |o| {
        Status {
            code: STATUS_BUSY,
            subcode: 0,
            error_name,
            message: text.as_bytes(),
        }
        .encode(o)
    });
    if ok.is_ok() {
        let _ = sock.write_all(&buf);
    }
    let _ = sock.shutdown(Shutdown::Both);
}

/// OpenIGTLink's STATUS code for "busy".
const STATUS_BUSY: u16 = 6;
