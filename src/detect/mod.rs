//! Detection: OpenCV-exact ORB ([`orb`], [`fast`], [`pyramid`]) and the steel-ball
//! marker detectors ([`markers`]).

pub mod dots;
pub mod fast;
pub mod markers;
pub mod orb;
pub mod pyramid;
