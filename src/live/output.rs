//! What the live engine hands out ([`LiveOutput`]: a recalibrated phase, a completed
//! cycle's CR/TRE, a refused input, a fallback to the CPU) and what it counts. Plain
//! values: uses the calibration's types only.

use crate::calibrate::estimate::{Estimated, ParamEstimate};
use crate::calibrate::eval::CrTre;
use crate::calibrate::frames::FrameMarkers;
use crate::solve::PhaseSolution;

/// Why an input was refused (the engine goes on).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Reject {
    #[error("unknown sequence {0} (1 or 2)")]
    Sequence(u32),
    #[error("sequence {sequence} frame {frame}: {width}×{height} frame, the dataset's frames are {want_w}×{want_h}")]
    Size {
        sequence: u8,
        frame: u32,
        width: usize,
        height: usize,
        want_w: usize,
        want_h: usize,
    },
    #[error("sequence {sequence}: tracker sample at t = {} s refused: {why}", crate::error::shown_number(*t))]
    Pose { sequence: u8, t: f64, why: String },
    #[error("sequence {sequence}: timestamp {} s is before the previous {} s", crate::error::shown_number(*t), crate::error::shown_number(*previous))]
    Backwards { sequence: u8, t: f64, previous: f64 },
    #[error("sequence {sequence}: frame {frame} does not follow frame {previous}")]
    Order {
        sequence: u8,
        frame: u32,
        previous: u32,
    },
    /// A value far ahead of its stream (a wild timestamp or frame index) that the next
    /// value showed to be wild: dropped, the stream goes on from before it.
    #[error("sequence {sequence}: {what} leapt ahead and the next ({next}) came before it: dropped as wild")]
    Wild {
        sequence: u8,
        what: String,
        next: String,
    },
    #[error("cycle {cycle} phase {phase}: {msg}")]
    Phase { cycle: u32, phase: u32, msg: String },
    #[error("sequence {sequence} frame {frame}: {msg}")]
    NoPose {
        sequence: u8,
        frame: u32,
        msg: String,
    },
}

impl Reject {
    /// The kind of refusal, in a word or two (what a flood of the same is counted as).
    pub fn kind(&self) -> &'static str {
        match self {
            Reject::Sequence(_) => "unknown sequence",
            Reject::Size { .. } => "frame size",
            Reject::Pose { .. } => "tracker sample",
            Reject::Backwards { .. } => "backwards",
            Reject::Order { .. } => "frame order",
            Reject::Wild { .. } => "wild",
            Reject::Phase { .. } => "phase",
            Reject::NoPose { .. } => "no pose",
        }
    }
}

/// What the engine has seen.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LiveCounts {
    pub frames: u64,
    pub poses: u64,
    pub rejected: u64,
    pub phases: u64,
    pub cycles: u64,
    /// Tracker samples shed by the engine's bounds (older than
    /// [`POSE_WINDOW_S`](super::POSE_WINDOW_S) behind the newest, or past
    /// [`MAX_POSES`](super::MAX_POSES)).
    pub poses_shed: u64,
    /// Frames shed while waiting for the other sequence's frame of their phase
    /// ([`MAX_UNPAIRED`](super::MAX_UNPAIRED)).
    pub unpaired_shed: u64,
    /// Phases shed from the kept history ([`MAX_HISTORY_CYCLES`](super::MAX_HISTORY_CYCLES)).
    pub history_shed: u64,
}

/// One recalibrated phase.
#[derive(Debug, Clone)]
pub struct LivePhase {
    pub cycle: u32,
    pub phase: u32,
    pub frames: [Option<FrameMarkers>; 2],
    pub solution: Option<PhaseSolution>,
}

/// A completed cycle's evaluation (README, protocols): leave-one-phase-out within the cycle, and
/// cross-cycle against the first cycle the engine saw.
#[derive(Debug, Clone)]
pub struct LiveCycle {
    pub cycle: u32,
    pub solved: usize,
    pub leave_one_phase_out: Option<CrTre>,
    pub cross_cycle: Option<CrTre>,
    /// The shared parameters refreshed from the cycles seen so far, this one included
    /// (when the engine estimates them); applied from the next cycle's phases on.
    pub estimated: Option<Estimated>,
}

impl std::fmt::Display for LiveCycle {
    /// "cycle C: N phases solved; LOPO CR … TRE … mm; cross-cycle …".
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let show = |e: Option<CrTre>| {
            e.map_or("-".to_string(), |v| {
                format!("CR {:.3} TRE {:.3} mm", v.cr_mm, v.tre_mm)
            })
        };
        write!(
            f,
            "cycle {}: {} phases solved; LOPO {}; cross-cycle {}",
            self.cycle,
            self.solved,
            show(self.leave_one_phase_out),
            show(self.cross_cycle)
        )?;
        if let Some(e) = &self.estimated {
            let one = |p: &ParamEstimate, unit: &str, scale: f64| match p.value {
                Some(v) if p.is_applied() => format!("{:+.3} {unit}", v * scale),
                Some(v) => format!(
                    "{:+.3} {unit} (consistent with none: not applied)",
                    v * scale
                ),
                None => "not identified".to_string(),
            };
            write!(
                f,
                "; offset {}, lag {}",
                one(&e.offset_mm, "mm", 1.0),
                one(&e.lag_s, "ms", 1e3)
            )?;
        }
        Ok(())
    }
}

#[derive(Debug, Clone)]
pub enum LiveOutput {
    Phase(Box<LivePhase>),
    Cycle(Box<LiveCycle>),
    /// A frame accepted earlier that could not be used after all (no tracker pose within
    /// reach of its timestamp): counted in `rejected`.
    Rejected(Reject),
    /// The GPU failed; the work was done on the CPU and the engine stays there.
    Fallback(String),
}
