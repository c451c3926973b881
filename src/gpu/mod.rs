//! The GPU path (wgpu 30): one [`GpuContext`] injected into every kernel, so tests and
//! benches share it; one host module per kernel of `shaders/`. Uses the CPU modules whose
//! twins the kernels are (detect, solve) and the image; the calibration's backend uses it.
//! Device and polling code live here and in `context.rs` only.

pub mod brief;
pub mod context;
pub mod fast;
pub mod harris;
pub mod markers;
pub mod orb;
pub mod orient;
pub mod points;
pub mod pso;
pub mod pyramid;

pub use context::{pack_pixels, GpuContext, Step};
