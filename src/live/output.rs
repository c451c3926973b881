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
    #[error("sequence {sequence}: pose at t = {t} s is not finite or its quaternion norm {norm} is not 1")]
    Pose { sequence: u8, t: f64, norm: f64 },
    #[error("sequence {sequence}: timestamp {t} s is before the previous {previous} s")]
    Backwards { sequence: u8, t: f64, previous: f64 },
    #[error("sequence {sequence}: frame {frame} does not follow frame {previous}")]
    Order {
        sequence: u8,
        frame: u32,
        previous: u32,
    },
    #[error("sequence {sequence} frame {frame}: {msg}")]
    NoPose {
        sequence: u8,
        frame: u32,
        msg: String,
    },
}

/// What the engine has seen.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LiveCounts {
    pub frames: u64,
    pub poses: u64,
    pub rejected: u64,
    pub phases: u64,
    pub cycles: u64,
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
