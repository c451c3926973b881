//! The live stack: the engine ([`LiveEngine`], transport-free: samples and frames in as
//! they arrive, each phase recalibrated as soon as it can be) and the processes that run
//! it over iceoryx2 and OpenIGTLink ([`stream`]). Uses the calibration and the stages
//! below it, the wire crates `sonocal-ipc` and `sonocal-igtl`; only bench and the command
//! line use it. `engine.rs` (with `engine/cycle.rs`, a cycle's end) is the engine,
//! `output.rs` what it hands out.

mod engine;
pub mod order;
mod output;
pub mod stream;

pub use engine::bounds::Buffered;
pub use engine::{
    LiveEngine, ESTIMATION_CYCLES, MAX_ESTIMATION_POSES, MAX_HISTORY_CYCLES, MAX_POSES,
    MAX_UNPAIRED, MAX_WAITING, POSE_WINDOW_S,
};
pub use output::{LiveCounts, LiveCycle, LiveOutput, LivePhase, Reject};
