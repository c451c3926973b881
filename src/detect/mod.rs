//! Detection in one frame, on the CPU: OpenCV-exact ORB ([`orb`], [`fast`],
//! [`pyramid`]), the steel-ball marker detector ([`markers`]) and the N-wire phantom's
//! bright dots ([`dots`]). Uses the image, the recording's geometry and rng only; the GPU
//! kernels ([`crate::gpu`]) are held to these.

pub mod dots;
pub mod fast;
pub mod markers;
pub mod orb;
pub mod pyramid;
