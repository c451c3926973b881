//! How every live process waits and fails: on iceoryx2 events, in slices short enough
//! that a stop seen by one thread ends the others; iceoryx2's errors as the crate's.
//! Uses `sonocal-ipc` and the crate's error only.

use std::time::{Duration, Instant};

use sonocal_ipc as ipc;
use sonocal_ipc::iceoryx2::node::NodeWaitFailure;

use crate::error::Error;

pub(super) fn ipc_err(e: ipc::IpcError) -> Error {
    Error::Invalid(format!("iceoryx2: {e}"))
}

pub(super) fn io2<E: std::fmt::Debug>(what: &'static str) -> impl Fn(E) -> Error {
    move |e| Error::Invalid(format!("iceoryx2: {what}: {e:?}"))
}

/// How long `acquire` keeps its ports after the last sample.
pub const LINGER: Duration = Duration::from_millis(500);

/// Set when any loop of this process sees SIGINT/SIGTERM: iceoryx2 reports a termination
/// request to one waiter, and `acquire` publishing both streams from two threads must
/// end both.
pub(super) static STOPPING: std::sync::atomic::AtomicBool =
    std::sync::atomic::AtomicBool::new(false);

/// The process whose end ends this one (0: none).
static PARENT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);

/// From now on every wait of this process ends it as a stop request would once its
/// parent `pid` is gone (the parent was killed, even by SIGKILL: this process is then
/// handed to another parent). `demo --live` starts its acquisition processes so, and
/// none outlives it.
pub fn exit_with_parent(pid: u32) {
    PARENT.store(pid, std::sync::atomic::Ordering::Relaxed);
}

fn orphaned() -> bool {
    let p = PARENT.load(std::sync::atomic::Ordering::Relaxed);
    p != 0 && std::os::unix::process::parent_id() != p
}

/// Waits on `node` for `d`, in slices of at most 100 ms so that a stop seen by another
/// thread ends this one too; false when the process is asked to end (or its parent,
/// [`exit_with_parent`], is gone).
pub(super) fn wait_or_stop(node: &ipc::iceoryx2::node::Node<ipc::Svc>, d: Duration) -> bool {
    use std::sync::atomic::Ordering;
    let until = Instant::now() + d;
    loop {
        if STOPPING.load(Ordering::Relaxed) {
            return false;
        }
        if orphaned() {
            STOPPING.store(true, Ordering::Relaxed);
            return false;
        }
        let left = until.saturating_duration_since(Instant::now());
        match node.wait(left.min(Duration::from_millis(100))) {
            Err(NodeWaitFailure::TerminationRequest) => {
                STOPPING.store(true, Ordering::Relaxed);
                return false;
            }
            // Any signal iceoryx2 catches cuts the sleep short (SIGINT/SIGTERM too: the
            // next wait reports them): sleep on until `until`.
            Err(NodeWaitFailure::Interrupt) => continue,
            Ok(()) if left <= Duration::from_millis(100) => return true,
            Ok(()) => {}
        }
    }
}
