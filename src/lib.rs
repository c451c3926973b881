//! sonocal: dynamic ultrasound calibration for a breast intervention robot, after
//! Guo et al., "Calibration method for a breast intervention robot based on
//! four-dimensional ultrasound image guidance", Autonomous Robots (2022).
//!
//! The CPU reference path: simulate or read a dataset ([`sim`], [`io`]), find the
//! markers in every frame ([`detect`]), solve the breast rotation of every breathing
//! phase ([`solve`]), and evaluate CR and TRE ([`eval`]). [`calibrate`] runs it all.
//! The GPU path ([`gpu`], `shaders/`) runs marker detection, ORB and the swarm; the CPU
//! path is its oracle and fallback. [`bench`](mod@bench) times both on one fixture.

pub mod bench;
pub mod calibrate;
pub mod detect;
pub mod error;
pub mod geometry;
pub mod gpu;
pub mod image;
pub mod io;
pub mod live;
pub mod nwire;
pub mod par;
pub mod recording;
pub mod report;
pub mod rng;
pub mod sim;
pub mod solve;

// The paths of the flat layout before issue #13, kept so that moving a file breaks no
// user: `sonocal::dataset::Dataset`, `sonocal::eval::evaluate`, `sonocal::stream::serve`, …
pub use calibrate::{backend, estimate, eval, identity, uncertainty};
pub use live::stream;
pub use recording as dataset;
pub use report::{paper, plot};

pub use error::{Error, Result};
pub use image::{GrayImage, GrayView};
pub use recording::{Dataset, DatasetMeta};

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

/// The live services' names under a prefix (`sonocal` by default).
pub fn stream_names(prefix: &str) -> sonocal_ipc::Names {
    sonocal_ipc::Names::new(prefix)
}
