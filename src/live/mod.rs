//! The live stack.

mod engine;
pub mod stream;

pub use engine::*;
