//! SIGINT and SIGTERM for the commands that only write (a simulation into a folder, a
//! conversion): they finish or remove the frame in hand instead of dying half-way.
//! iceoryx2's handlers (through `sonocal-ipc`) record the signal; nothing else is used.

static CATCHING: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// From now on SIGINT/SIGTERM no longer end the process at once: long writers (a
/// simulation into a folder, a conversion) see [`interrupted`] between frames, remove
/// what they half-wrote and return an error. For the commands that only write; a process
/// that never calls this ends on those signals as usual.
pub fn catch_interrupts() {
    CATCHING.store(true, std::sync::atomic::Ordering::Relaxed);
    let _ = sonocal_ipc::stop_requested();
}

/// Whether SIGINT/SIGTERM arrived since [`catch_interrupts`] (always false without it).
pub fn interrupted() -> bool {
    CATCHING.load(std::sync::atomic::Ordering::Relaxed) && sonocal_ipc::stop_requested()
}
