//! What a calibration is asked to do ([`CalibrationConfig`], the gates) and one frame's
//! detection with it ([`detect_frame`]): shared by the pipeline, the backends and the
//! live engine. Uses the detectors and the solver's settings only.

use crate::calibrate::estimate::EstimateMode;
use crate::detect::markers::{
    detect_markers, paper_orb_markers, Detection, Detector, MarkerParams,
};
use crate::geometry::RotationMode;
use crate::image::GrayView;
use crate::recording::DatasetMeta;
use crate::rng::fold_seed;
use crate::solve::{FitnessMode, SolverConfig, SwarmConfig};

/// A truth marker counts as found when a detection with its identity lies this close.
pub const RECALL_GATE_PX: f64 = 3.0;
/// Identity tracking: a marker is followed from one frame to the next within this distance.
pub const TRACK_GATE_PX: f64 = 15.0;
/// The paper's extraction merges keypoints closer than this (a ball is ~17 px wide at
/// 0.1148 mm/px; neighbouring balls are ~98 px apart).
pub const ORB_MERGE_PX: f64 = 20.0;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationConfig {
    pub detector: Detector,
    pub fitness: FitnessMode,
    pub rotation: RotationMode,
    pub seed: u64,
    pub swarm: SwarmConfig,
    pub refine: bool,
    /// Shared parameters estimated from the recording (offset, lag).
    pub estimate: EstimateMode,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        CalibrationConfig {
            detector: Detector::Markers,
            fitness: FitnessMode::Full,
            rotation: RotationMode::Unit,
            seed: 1,
            swarm: SwarmConfig::default(),
            refine: true,
            estimate: EstimateMode::Auto,
        }
    }
}

impl CalibrationConfig {
    /// The per-phase solver's settings (the seed folded to the swarm's 32 bits).
    pub fn solver(&self) -> SolverConfig {
        SolverConfig {
            rotation: self.rotation,
            fitness: self.fitness,
            swarm: self.swarm,
            refine: self.refine,
            seed: fold_seed(self.seed),
        }
    }

    /// The paper's own choices: ORB extraction, eq. 12, eq. 2–3 as printed.
    pub fn paper() -> Self {
        CalibrationConfig {
            detector: Detector::Orb,
            fitness: FitnessMode::Paper,
            rotation: RotationMode::Paper,
            ..Self::default()
        }
    }
}

/// One frame's detections with `config`'s detector, the pixels read where they lie (the
/// ORB extraction copies them: its pyramid owns level 0).
pub fn detect_frame(
    config: &CalibrationConfig,
    meta: &DatasetMeta,
    sequence: u8,
    img: GrayView<'_>,
) -> Vec<Detection> {
    let count = meta.markers(sequence).len();
    match config.detector {
        Detector::Markers => detect_markers(img, &MarkerParams::of(meta, count)),
        Detector::Orb => paper_orb_markers(&img.to_owned(), count, ORB_MERGE_PX),
    }
}
