//! sonocal: dynamic ultrasound calibration for a breast intervention robot, after
//! Guo et al., "Calibration method for a breast intervention robot based on
//! four-dimensional ultrasound image guidance", Autonomous Robots (2022).
//!
//! The rooms, by the stages a frame travels; each uses only the rooms above it in this
//! list (and its own folder's `mod.rs` says what it may use):
//!
//! - foundations: [`geometry`] (frames, eq. 1–6, quaternions), [`image`], [`rng`],
//!   [`par`] (the one way the crate uses cores), [`stopwatch`] (the stage clock),
//!   [`error`], [`interrupt`];
//! - the input in memory: [`recording`] (a dataset), [`sim`] (the simulated phantom);
//! - one frame: [`detect`] (the marker detector, OpenCV-exact ORB); one phase: [`solve`]
//!   (swarm + Levenberg–Marquardt); the same on a GPU: [`gpu`] (`shaders/`), held to the
//!   CPU path, which is its oracle and fallback;
//! - files: [`io`] (the dataset folder, PNG, PLUS's sequence files and XML; it checks a
//!   dataset's ball size against the detector's range and writes simulations);
//! - a calibration: [`calibrate`] (the pipeline, its backends, identities, CR/TRE,
//!   uncertainty, the shared parameters estimated from the recording);
//! - beside it: [`nwire`] (PLUS's N-wire phantom, image → probe) and [`temporal`]
//!   (PLUS's temporal calibration: the tracker's lag from a water-tank recording);
//! - the output: [`report`] (the result file, tables, figures, the paper's example);
//! - live: [`live`] (the engine, and its processes over iceoryx2 and OpenIGTLink);
//! - [`bench`](mod@bench): times the CPU and GPU paths on one fixture.
//!
//! The wire contracts are crates of their own, which use none of these rooms:
//! `sonocal-ipc` (`ipc/`, the live messages) and `sonocal-igtl` (`igtl/`, OpenIGTLink).

pub mod bench;
pub mod calibrate;
pub mod detect;
pub mod error;
pub mod geometry;
pub mod gpu;
pub mod image;
pub mod interrupt;
pub mod io;
pub mod live;
pub mod nwire;
pub mod par;
pub mod recording;
pub mod report;
pub mod rng;
pub mod sim;
pub mod solve;
pub mod stopwatch;
pub mod temporal;

// The paths of the flat layout before issue #13, kept so that moving a file breaks no
// user: `sonocal::dataset::Dataset`, `sonocal::eval::evaluate`, `sonocal::stream::serve`, …
pub use calibrate::{backend, estimate, eval, identity, uncertainty};
pub use live::stream;
pub use recording as dataset;
pub use report::{paper, plot};

pub use error::{Error, Result};
pub use image::{GrayImage, GrayView};
pub use interrupt::{catch_interrupts, interrupted};
pub use recording::{Dataset, DatasetMeta};

/// The live services' names under a prefix (`sonocal` by default).
pub fn stream_names(prefix: &str) -> sonocal_ipc::Names {
    sonocal_ipc::Names::new(prefix)
}
