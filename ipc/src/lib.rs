//! sonocal's live message contract (docs/formats.md) over iceoryx2 shared memory: the message
//! types, the service names, and one function per service that both sides call to open
//! it, so that publishers and subscribers always agree on its settings.
//!
//! Uses iceoryx2 and bytemuck only: the engine (`sonocal`) and every acquisition process
//! depend on this crate, never the other way.
//!
//! - `frames`: each frame a `[u8]` slice (row-major 8-bit pixels) with a [`FrameHeader`]
//!   user header; the subscriber's queue overflows safely (the oldest frame is lost, the
//!   header's `sample` number shows the gap) so acquisition never stalls.
//! - `poses`: one [`PoseMsg`] per tracker sample.
//! - `phases`: one [`PhaseMsg`] per recalibrated breathing phase; `cycles`: one
//!   [`CycleMsg`] per completed cycle.
//! - `wake/engine` and `wake/results`: event services; a publisher notifies after each
//!   send so that the other side waits on events, never polls.

use core::time::Duration;

/// The iceoryx2 this contract is built on, for the processes that use it.
pub use iceoryx2;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

/// The service variant: inter-process, shared memory.
pub type Svc = ipc::Service;

/// Most markers per curve a [`PhaseMsg`] carries.
pub const MAX_MARKERS: usize = 8;
/// Frames a subscriber holds before the oldest is overwritten (two seconds at 30 fps per
/// sequence).
pub const FRAME_QUEUE: usize = 120;
/// Tracker samples a subscriber holds (two seconds at 60 Hz per sequence).
pub const POSE_QUEUE: usize = 256;
/// Results a watcher holds.
pub const RESULT_QUEUE: usize = 256;
/// Publishers a service admits at once: a restarted process may come back before the dead
/// one's port is cleaned up.
pub const MAX_PUBLISHERS: usize = 4;
pub const MAX_SUBSCRIBERS: usize = 8;
/// Largest frame the frames service accepts (bytes).
pub const MAX_FRAME_BYTES: usize = 4096 * 4096;

/// A frame's user header.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("sonocal::FrameHeader")]
pub struct FrameHeader {
    /// 1 (curve C1) or 2 (curve C2).
    pub sequence: u32,
    /// Frame index within the sequence (phase = frame mod frames per cycle).
    pub frame: u32,
    pub width: u32,
    pub height: u32,
    /// Acquisition time on the frame grabber's clock, ns.
    pub timestamp_ns: u64,
    /// The publisher's running sample number: a gap is a lost frame.
    pub sample: u64,
    /// Wall clock (ns since the Unix epoch) when the sample was sent, for latency.
    pub published_ns: u64,
}

/// One tracker sample.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("sonocal::PoseMsg")]
pub struct PoseMsg {
    pub sequence: u32,
    /// 0: valid; anything else is the tracker's error code and the sample is not used.
    pub status: u32,
    /// Time on the tracker's clock, ns.
    pub timestamp_ns: u64,
    pub sample: u64,
    pub published_ns: u64,
    /// NDI order `(w, x, y, z)`.
    pub quaternion: [f64; 4],
    /// mm.
    pub translation: [f64; 3],
}

/// Stop rules as numbers: 0 none (not solved), 1 target, 2 stagnation, 3 max_iter.
pub const STOP_NAMES: [&str; 4] = ["none", "target", "stagnation", "max_iter"];

/// One recalibrated phase: what a result gives for a phase (docs/formats.md).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("sonocal::PhaseMsg")]
pub struct PhaseMsg {
    pub cycle: u32,
    pub phase: u32,
    /// 1 when a solution exists.
    pub solved: u32,
    pub stop: u32,
    pub iterations: u32,
    /// Markers per curve in `markers_px` (the rest is padding).
    pub marker_count: [u32; 2],
    /// Bit i of curve c set when marker i was found in that frame.
    pub found_mask: [u32; 2],
    pub pad: u32,
    pub theta_rad: f64,
    pub axis: [f64; 3],
    pub rotation_vector: [f64; 3],
    pub fitness: f64,
    pub markers_px: [[[f64; 2]; MAX_MARKERS]; 2],
    /// `T_I^M` per curve, row-major.
    pub image_to_breast: [[f64; 16]; 2],
    /// From the later of the phase's two frames being published to this result, ns.
    pub latency_ns: u64,
    pub published_ns: u64,
    pub frames_dropped: u64,
    pub rejected: u64,
}

impl Default for PhaseMsg {
    fn default() -> Self {
        PhaseMsg {
            cycle: 0,
            phase: 0,
            solved: 0,
            stop: 0,
            iterations: 0,
            marker_count: [0; 2],
            found_mask: [0; 2],
            pad: 0,
            theta_rad: f64::NAN,
            axis: [f64::NAN; 3],
            rotation_vector: [f64::NAN; 3],
            fitness: f64::NAN,
            markers_px: [[[f64::NAN; 2]; MAX_MARKERS]; 2],
            image_to_breast: [[f64::NAN; 16]; 2],
            latency_ns: 0,
            published_ns: 0,
            frames_dropped: 0,
            rejected: 0,
        }
    }
}

/// One completed cycle's evaluation (NaN where a protocol has no test markers).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("sonocal::CycleMsg")]
pub struct CycleMsg {
    pub cycle: u32,
    pub solved: u32,
    pub lopo_cr_mm: f64,
    pub lopo_tre_mm: f64,
    pub cross_cr_mm: f64,
    pub cross_tre_mm: f64,
    pub frames: u64,
    pub frames_dropped: u64,
    pub rejected: u64,
    /// The shared parameters refreshed from the cycles so far (this one included),
    /// applied from the next cycle's phases on. Bit 0: the offset, bit 1: the lag;
    /// `estimated`: asked for, `identified`: the data fix it (its value and 95 % interval
    /// are then set; NaN otherwise).
    pub estimated: u32,
    pub identified: u32,
    /// Axial echo-to-centre offset, mm.
    pub offset_mm: f64,
    pub offset_ci95_mm: [f64; 2],
    /// Tracker–image lag, s (how late the frames' timestamps are).
    pub lag_s: f64,
    pub lag_ci95_s: [f64; 2],
    /// Same bits: identified and its interval excludes 0, so the engine applies it (one
    /// identified but consistent with 0 is reported and left at 0).
    pub applied: u32,
    /// Zero; keeps the size a multiple of 8.
    pub reserved: u32,
}

/// Asks the process `pid` to end (SIGTERM), as an operator's `kill` would: a node ended
/// so leaves its iceoryx2 resources removed, where SIGKILL would leave them behind.
/// Returns whether the signal was sent.
pub fn terminate(pid: u32) -> bool {
    use iceoryx2_bb_posix::process::{Process, ProcessId};
    use iceoryx2_bb_posix::signal::Signal;
    let Ok(pid) = i32::try_from(pid) else {
        return false;
    };
    Process::from_pid(ProcessId::new(pid))
        .send_signal(Signal::Terminate)
        .is_ok()
}

static STOP_SEEN: core::sync::atomic::AtomicBool = core::sync::atomic::AtomicBool::new(false);
/// iceoryx2's signal handlers were installed (by the first [`stop_requested`] or [`node`]).
static HANDLERS: core::sync::atomic::AtomicBool = core::sync::atomic::AtomicBool::new(false);

/// Whether this process was asked to end (SIGINT or SIGTERM) since the first call, which
/// installs the handlers: from then on those signals no longer end the process, so a
/// long writer that polls this between steps can remove what it half-wrote and stop.
/// Sticky: once true, always true.
pub fn stop_requested() -> bool {
    use core::sync::atomic::Ordering;
    use iceoryx2_bb_posix::signal::SignalHandler;
    if STOP_SEEN.load(Ordering::Relaxed) {
        return true;
    }
    HANDLERS.store(true, Ordering::Relaxed);
    if SignalHandler::termination_requested() {
        STOP_SEEN.store(true, Ordering::Relaxed);
        return true;
    }
    false
}

/// Any failure of the transport, with what was being done.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IpcError(pub String);

impl core::fmt::Display for IpcError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for IpcError {}

pub type Result<T> = core::result::Result<T, IpcError>;

fn ctx<E: core::fmt::Debug>(what: &str) -> impl FnOnce(E) -> IpcError + '_ {
    move |e| IpcError(format!("{what}: {e:?}"))
}

/// Service names under a prefix (the default `sonocal`; tests use unique ones).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Names {
    pub prefix: String,
}

impl Names {
    pub fn new(prefix: &str) -> Self {
        Names {
            prefix: prefix.trim_end_matches('/').to_string(),
        }
    }

    fn name(&self, leaf: &str) -> Result<ServiceName> {
        let n = format!("{}/{leaf}", self.prefix);
        ServiceName::new(&n).map_err(ctx(&format!("service name {n:?}")))
    }
}

/// A node named after its role, with iceoryx2's handling of SIGINT/SIGTERM (the waits
/// return a termination request). Creating a node also removes what dead nodes left.
pub fn node(role: &str) -> Result<Node<Svc>> {
    // iceoryx2 warns that it runs on its default configuration; say only errors unless
    // IOX2_LOG_LEVEL asks for more.
    set_log_level_from_env_or(LogLevel::Error);
    let name = NodeName::new(role).map_err(ctx("node name"))?;
    let node = NodeBuilder::new()
        .name(&name)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<Svc>()
        .map_err(ctx("creating the iceoryx2 node"))?;
    // iceoryx2 installs its SIGINT/SIGTERM handlers on their first query, not with the
    // node: query once now, so that a signal between here and the first wait (a process
    // told to stop as soon as it said it is ready) ends it cleanly instead of killing it.
    // Only the process's first query: a later one could take a signal the handlers had
    // already recorded away from the waits that end the loops.
    if !HANDLERS.swap(true, core::sync::atomic::Ordering::Relaxed) {
        stop_requested();
    }
    Ok(node)
}

pub type FramesService =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], FrameHeader>;
pub type PosesService =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, PoseMsg, ()>;
pub type PhasesService =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, PhaseMsg, ()>;
pub type CyclesService =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, CycleMsg, ()>;
pub type EventService = iceoryx2::service::port_factory::event::PortFactory<Svc>;

pub fn frames_service(node: &Node<Svc>, names: &Names) -> Result<FramesService> {
    node.service_builder(&names.name("frames")?)
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(FRAME_QUEUE)
        .history_size(0)
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .open_or_create()
        .map_err(ctx("opening the frames service"))
}

/// A service of fixed-size messages with a subscriber queue of `queue` that overflows
/// safely: the settings every service but the frames one shares.
fn fixed_service<T: core::fmt::Debug + ZeroCopySend>(
    node: &Node<Svc>,
    names: &Names,
    leaf: &str,
    queue: usize,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, T, ()>> {
    node.service_builder(&names.name(leaf)?)
        .publish_subscribe::<T>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(queue)
        .history_size(0)
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .open_or_create()
        .map_err(ctx(&format!("opening the {leaf} service")))
}

pub fn poses_service(node: &Node<Svc>, names: &Names) -> Result<PosesService> {
    fixed_service(node, names, "poses", POSE_QUEUE)
}

pub fn phases_service(node: &Node<Svc>, names: &Names) -> Result<PhasesService> {
    fixed_service(node, names, "phases", RESULT_QUEUE)
}

pub fn cycles_service(node: &Node<Svc>, names: &Names) -> Result<CyclesService> {
    fixed_service(node, names, "cycles", RESULT_QUEUE)
}

/// An event service for wake-ups.
fn wake_service(
    node: &Node<Svc>,
    names: &Names,
    leaf: &str,
    notifiers: usize,
) -> Result<EventService> {
    node.service_builder(&names.name(leaf)?)
        .event()
        .max_notifiers(notifiers)
        .max_listeners(MAX_SUBSCRIBERS)
        .open_or_create()
        .map_err(ctx(&format!("opening the {leaf} service")))
}

/// The engine's wake-up: acquisition notifies after each frame or pose.
pub fn engine_wake(node: &Node<Svc>, names: &Names) -> Result<EventService> {
    wake_service(node, names, "wake/engine", 2 * MAX_PUBLISHERS)
}

/// The watchers' wake-up: the engine notifies after each result.
pub fn results_wake(node: &Node<Svc>, names: &Names) -> Result<EventService> {
    wake_service(node, names, "wake/results", MAX_PUBLISHERS)
}

pub type FramePublisher = Publisher<Svc, [u8], FrameHeader>;
pub type FrameSubscriber = Subscriber<Svc, [u8], FrameHeader>;
pub type PosePublisher = Publisher<Svc, PoseMsg, ()>;
pub type PoseSubscriber = Subscriber<Svc, PoseMsg, ()>;

/// A frames publisher sized for `bytes`-byte frames; never blocks (a full subscriber
/// loses its oldest frame).
pub fn frame_publisher(service: &FramesService, bytes: usize) -> Result<FramePublisher> {
    if bytes == 0 || bytes > MAX_FRAME_BYTES {
        return Err(IpcError(format!(
            "a {bytes}-byte frame is outside 1..={MAX_FRAME_BYTES} bytes"
        )));
    }
    service
        .publisher_builder()
        .initial_max_slice_len(bytes)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .max_loaned_samples(2)
        .create()
        .map_err(ctx("creating the frames publisher"))
}

pub fn pose_publisher(service: &PosesService) -> Result<PosePublisher> {
    service
        .publisher_builder()
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(ctx("creating the poses publisher"))
}

pub fn notifier(service: &EventService) -> Result<Notifier<Svc>> {
    service
        .notifier_builder()
        .create()
        .map_err(ctx("creating a notifier"))
}

pub fn listener(service: &EventService) -> Result<Listener<Svc>> {
    service
        .listener_builder()
        .create()
        .map_err(ctx("creating a listener"))
}

/// Wall clock now, ns since the Unix epoch (shared by every process on the machine).
pub fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Removes what dead nodes left behind; returns how many were found.
pub fn cleanup_dead_nodes() -> usize {
    let mut dead = 0;
    let _ = Node::<Svc>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            dead += 1;
            let _ = view.blocking_remove_stale_resources(Duration::from_millis(100));
        }
        CallbackProgression::Continue
    });
    dead
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_are_fixed() {
        assert_eq!(core::mem::size_of::<FrameHeader>(), 40);
        assert_eq!(core::mem::size_of::<PoseMsg>(), 88);
        assert_eq!(core::mem::size_of::<PhaseMsg>(), 648);
        assert_eq!(core::mem::size_of::<CycleMsg>(), 128);
        assert_eq!(core::mem::align_of::<CycleMsg>(), 8);
        assert_eq!(core::mem::offset_of!(CycleMsg, estimated), 64);
        assert_eq!(core::mem::offset_of!(CycleMsg, offset_mm), 72);
        assert_eq!(core::mem::offset_of!(CycleMsg, lag_ci95_s), 104);
        assert_eq!(core::mem::offset_of!(CycleMsg, applied), 120);
    }

    /// Every message's size, alignment and field offsets are ipc/layout.json's, which the
    /// Python twins (python/sonocal_ipc) are checked against too.
    #[test]
    fn layouts_match_layout_json() {
        fn size_of_field<T, F>(_: fn(&T) -> &F) -> usize {
            core::mem::size_of::<F>()
        }
        macro_rules! layout {
            ($t:ty; $($f:ident),*) => {
                (
                    core::mem::size_of::<$t>(),
                    core::mem::align_of::<$t>(),
                    vec![$((
                        stringify!($f).to_string(),
                        core::mem::offset_of!($t, $f),
                        size_of_field(|m: &$t| &m.$f),
                    )),*],
                )
            };
        }
        let rust = [
            (
                "sonocal::FrameHeader",
                layout!(FrameHeader; sequence, frame, width, height,
                timestamp_ns, sample, published_ns),
            ),
            (
                "sonocal::PoseMsg",
                layout!(PoseMsg; sequence, status, timestamp_ns, sample,
                published_ns, quaternion, translation),
            ),
            (
                "sonocal::PhaseMsg",
                layout!(PhaseMsg; cycle, phase, solved, stop, iterations,
                marker_count, found_mask, pad, theta_rad, axis, rotation_vector, fitness,
                markers_px, image_to_breast, latency_ns, published_ns, frames_dropped,
                rejected),
            ),
            (
                "sonocal::CycleMsg",
                layout!(CycleMsg; cycle, solved, lopo_cr_mm, lopo_tre_mm,
                cross_cr_mm, cross_tre_mm, frames, frames_dropped, rejected, estimated,
                identified, offset_mm, offset_ci95_mm, lag_s, lag_ci95_s, applied, reserved),
            ),
        ];
        let text = include_str!("../layout.json");
        let file: serde_json::Value = serde_json::from_str(text).unwrap_or_default();
        let msgs = &file["messages"];
        assert_eq!(msgs.as_object().map(|m| m.len()), Some(rust.len()));
        for (name, (size, align, fields)) in rust {
            let m = &msgs[name];
            assert_eq!(m["size"].as_u64(), Some(size as u64), "{name} size");
            assert_eq!(m["align"].as_u64(), Some(align as u64), "{name} align");
            let listed: Vec<(String, usize, usize)> = m["fields"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .map(|f| {
                            (
                                f[0].as_str().unwrap_or("").to_string(),
                                f[1].as_u64().unwrap_or(u64::MAX) as usize,
                                f[2].as_u64().unwrap_or(u64::MAX) as usize,
                            )
                        })
                        .collect()
                })
                .unwrap_or_default();
            assert_eq!(
                listed, fields,
                "{name}: ipc/layout.json differs from the Rust type"
            );
        }
    }

    /// A frame goes through shared memory with its header, and a gap in the sample numbers
    /// shows the frames a slow subscriber lost.
    #[test]
    fn frames_round_trip_and_overflow_safely() -> Result<()> {
        let names = Names::new(&format!("sonocal-test-{}/rt", std::process::id()));
        let node = node("sonocal-ipc-test")?;
        let frames = frames_service(&node, &names)?;
        let sub = frames
            .subscriber_builder()
            .create()
            .map_err(ctx("subscriber"))?;
        let publisher = frame_publisher(&frames, 64 * 48)?;
        for k in 0..(FRAME_QUEUE as u64 + 5) {
            let mut s = publisher.loan_slice_uninit(64 * 48).map_err(ctx("loan"))?;
            *s.user_header_mut() = FrameHeader {
                sequence: 1,
                frame: k as u32,
                width: 64,
                height: 48,
                timestamp_ns: k * 33_000_000,
                sample: k,
                published_ns: wall_ns(),
            };
            let s = s.write_from_fn(|i| (i as u64 + k) as u8);
            s.send().map_err(ctx("send"))?;
        }
        let mut got = Vec::new();
        while let Some(s) = sub.receive().map_err(ctx("receive"))? {
            let h = *s.user_header();
            assert_eq!(s.payload().len(), 64 * 48);
            assert_eq!(s.payload()[10], (10 + h.sample) as u8);
            got.push(h.sample);
        }
        // The oldest five were overwritten; the rest arrive in order.
        assert_eq!(got.len(), FRAME_QUEUE);
        assert_eq!(got[0], 5);
        assert!(got.windows(2).all(|w| w[1] == w[0] + 1));
        Ok(())
    }
}
