//! What every stage of a calibration hands on: one frame's markers with its image →
//! bracket chain ([`FrameMarkers`]), one phase's two frames and solution
//! ([`PhaseResult`]), and a phase's solver input ([`observations`]). Uses the recording,
//! the geometry and the solver's types only.

use nalgebra::{Matrix4, Vector3};

use crate::error::Result;
use crate::geometry::{bracket_point, image_to_bracket, Pose};
use crate::recording::{Dataset, DatasetMeta};
use crate::solve::{MarkerObservation, PhaseSolution};

/// One frame's markers, identities assigned (`markers[i]` is marker i of the curve).
#[derive(Debug, Clone)]
pub struct FrameMarkers {
    pub sequence: u8,
    pub frame: u32,
    pub image_to_bracket: Matrix4<f64>,
    pub markers: Vec<Option<[f64; 2]>>,
    /// Detections the detector returned (before identity assignment).
    pub detected: usize,
}

impl FrameMarkers {
    pub fn found(&self) -> usize {
        self.markers.iter().filter(|m| m.is_some()).count()
    }
}

/// A frame's chain from its pose, no markers yet.
pub fn frame_chain(meta: &DatasetMeta, sequence: u8, frame: u32, pose: &Pose) -> FrameMarkers {
    FrameMarkers {
        sequence,
        frame,
        image_to_bracket: image_to_bracket(&meta.image, pose, &meta.bracket),
        markers: vec![None; meta.markers(sequence).len()],
        detected: 0,
    }
}

/// Frame `i` of the dataset with its pose-dependent chain and no markers yet.
pub(crate) fn frame_geometry(ds: &Dataset, i: usize) -> Result<FrameMarkers> {
    let f = &ds.frames[i];
    let pose = ds.frame_pose(f).map_err(|msg| crate::error::Error::Frame {
        path: ds.root.clone().unwrap_or_default().join("frames.csv"),
        sequence: f.sequence,
        frame: f.frame,
        msg,
    })?;
    Ok(frame_chain(&ds.meta, f.sequence, f.frame, &pose))
}

/// Frames whose marker positions (identities already known) come from elsewhere: the
/// truth, a previous run, another detector.
pub fn frames_with_markers(
    ds: &Dataset,
    markers: &[Vec<Option<[f64; 2]>>],
) -> Result<Vec<FrameMarkers>> {
    (0..ds.frames.len().min(markers.len()))
        .map(|i| {
            let mut fm = frame_geometry(ds, i)?;
            for (slot, m) in fm.markers.iter_mut().zip(&markers[i]) {
                *slot = *m;
            }
            fm.detected = fm.found();
            Ok(fm)
        })
        .collect()
}

/// One phase of one cycle, solved or not.
#[derive(Debug, Clone)]
pub struct PhaseResult {
    pub cycle: u32,
    pub phase: u32,
    /// Index into the frame-marker list of each sequence's frame for this phase.
    pub frames: [Option<usize>; 2],
    pub solution: Option<PhaseSolution>,
}

/// A phase's solver input: every identified marker of both sequences' frames.
pub fn observations(
    ds: &Dataset,
    frames: &[FrameMarkers],
    idx: [Option<usize>; 2],
) -> Vec<MarkerObservation> {
    phase_observations(&ds.meta, idx.map(|i| i.map(|i| &frames[i])))
}

/// [`observations`] from the phase's two frames themselves.
pub fn phase_observations(
    meta: &DatasetMeta,
    frames: [Option<&FrameMarkers>; 2],
) -> Vec<MarkerObservation> {
    let t0 = Vector3::from(meta.bracket_to_breast_translation_mm);
    let mut obs = Vec::new();
    for fm in frames.iter().flatten() {
        let truth = meta.markers(fm.sequence);
        for (i, m) in fm.markers.iter().enumerate() {
            if let (Some([u, v]), Some(p)) = (m, truth.get(i)) {
                obs.push(MarkerObservation {
                    curve: fm.sequence,
                    index: i as u8,
                    q: bracket_point(&fm.image_to_bracket, &meta.image, *u, *v),
                    b: Vector3::from(*p) - t0,
                });
            }
        }
    }
    obs
}
