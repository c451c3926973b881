//! What the live engine keeps, and its bounds: every buffer is held to a stated size,
//! and what falls out is counted ([`super::LiveCounts`]) and reported by `serve`.
//! An impl block of [`LiveEngine`] (it needs its fields) and the helpers it uses.

use super::LiveEngine;
use crate::calibrate::{Calibration, FrameMarkers, PhaseResult};
use crate::recording::{Dataset, PoseSample};

/// Frames of one sequence that may wait for their tracker sample (20 s at 30 fps).
pub const MAX_WAITING: usize = 600;
/// Tracker time kept behind a sequence's newest sample, s: longer than frames may wait
/// ([`MAX_WAITING`] at 30 fps). Older samples are shed and counted.
pub const POSE_WINDOW_S: f64 = 30.0;
/// Tracker samples kept per sequence whatever their times (32 s at 1 kHz); beyond it
/// the oldest are shed and counted.
pub const MAX_POSES: usize = 32_768;
/// Frames waiting for the other sequence's frame of their phase (the curves are scanned
/// one after the other, so a whole scan of one curve may wait: 36 min at 30 fps); beyond
/// it the oldest are shed and counted.
pub const MAX_UNPAIRED: usize = 65_536;
/// Tracker samples the live estimation keeps per sequence (from its oldest frame still
/// needed: 73 min at 60 Hz); beyond it the oldest are shed and counted.
pub const MAX_ESTIMATION_POSES: usize = 262_144;
/// Cycles of phases kept for a result file ([`LiveEngine::keep_history`]; ~40 kB a
/// cycle): beyond it the oldest cycle is shed and counted, and the result says so.
pub const MAX_HISTORY_CYCLES: usize = 2000;

/// How much the engine holds now ([`LiveEngine::buffered`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Buffered {
    /// Tracker samples per sequence.
    pub poses: [usize; 2],
    /// Tracker samples the live estimation keeps per sequence.
    pub estimation_poses: [usize; 2],
    /// Frames waiting for their tracker sample, per sequence.
    pub waiting: [usize; 2],
    /// Phases with one sequence's frame, waiting for the other's.
    pub unpaired: usize,
    /// Phases kept for a result file.
    pub history_phases: usize,
}

impl LiveEngine {
    /// Keep every phase and its frames (for a result file or the demo's tables at the
    /// end; memory grows with the run, ~40 kB a cycle).
    pub fn keep_history(&mut self) {
        self.history.get_or_insert_with(Default::default);
    }

    /// Everything recalibrated so far as a [`Calibration`], phases in (cycle, phase)
    /// order, evaluated as offline; `None` unless [`LiveEngine::keep_history`] was called.
    pub fn calibration(&self, truth: Option<&Dataset>) -> Option<Calibration> {
        let (frames, phases) = self.history.as_ref()?;
        let mut phases = phases.clone();
        phases.sort_by_key(|p| (p.cycle, p.phase));
        let mode = self.config.rotation;
        let evaluation = crate::calibrate::evaluate_with_intervals(&self.ds, frames, &phases, mode);
        // As offline, without the shared parameters' share (live, they change per cycle).
        let uncertainty =
            (self.config.detector == crate::detect::markers::Detector::Markers).then(|| {
                crate::calibrate::uncertainty::uncertainty(
                    &self.ds,
                    frames,
                    &phases,
                    mode,
                    self.config.fitness,
                    None,
                )
            });
        let truth = truth.and_then(|t| {
            crate::calibrate::evaluate_truth(t, frames, &phases, mode, uncertainty.as_ref())
        });
        let mut cal = Calibration {
            config: self.config,
            frames: frames.clone(),
            phases,
            evaluation,
            truth,
            backend: self.used.clone(),
            estimated: self.shared_latest().cloned(),
            warnings: (self.counts.history_shed > 0)
                .then(|| {
                    format!(
                        "the live engine keeps the newest {MAX_HISTORY_CYCLES} cycles for a result: {} earlier phases were shed and are not in it",
                        self.counts.history_shed
                    )
                })
                .into_iter()
                .chain(uncertainty.iter().flat_map(|u| u.warnings.clone()))
                .collect(),
            uncertainty,
            verdict: crate::calibrate::verdict::Verdict::unjudged(),
            phasing: crate::calibrate::breathing::phasing(&self.ds, frames),
        };
        cal.verdict = crate::calibrate::verdict::verdict(&self.ds, &cal, None);
        Some(cal)
    }

    /// How much the engine holds now: each number stays within its bound.
    pub fn buffered(&self) -> Buffered {
        Buffered {
            poses: [self.poses[0].len(), self.poses[1].len()],
            estimation_poses: self
                .shared
                .as_ref()
                .map_or([0, 0], |s| [s.poses[0].len(), s.poses[1].len()]),
            waiting: [self.waiting[0].len(), self.waiting[1].len()],
            unpaired: self.pending.len(),
            history_phases: self.history.as_ref().map_or(0, |h| h.1.len()),
        }
    }

    /// A tracker sample in order: kept (within [`POSE_WINDOW_S`] and [`MAX_POSES`] of the
    /// newest; what falls out is counted as shed).
    pub(super) fn take_pose(&mut self, s: usize, sample: PoseSample) {
        let t = sample.timestamp_s;
        if let Some(sh) = &mut self.shared {
            sh.poses[s].push(sample);
            // The estimation needs the samples from its oldest frame on (the window's, or
            // one waiting for its phase), a lag's reach before it; with no frame, none
            // older than the main list keeps. Looked at every 1024 samples.
            if sh.poses[s].len() % 1024 == 0 {
                let seq = s as u8 + 1;
                let waiting = sh
                    .raw
                    .range((seq, 0)..=(seq, u32::MAX))
                    .next()
                    .map(|r| r.1 .0);
                let solved = sh
                    .window
                    .iter()
                    .filter_map(|p| p.frames[s].as_ref())
                    .map(|f| f.timestamp_s)
                    .next();
                let oldest = waiting
                    .into_iter()
                    .chain(solved)
                    .fold(f64::INFINITY, f64::min);
                let reach = 1.0
                    + 2.0 * crate::calibrate::estimate::LAG_BOUND_S
                    + self.ds.meta.tracker_lag_s.abs();
                let cut = if oldest.is_finite() {
                    oldest - reach
                } else {
                    t - POSE_WINDOW_S
                };
                let list = &mut sh.poses[s];
                let n = list.partition_point(|p| p.timestamp_s < cut);
                let n = n.max(list.len().saturating_sub(MAX_ESTIMATION_POSES));
                // Only what the cap takes was still needed: counted.
                let needed = list[..n].iter().filter(|p| p.timestamp_s >= cut).count();
                self.counts.poses_shed += needed as u64;
                list.drain(..n);
            }
        }
        self.poses[s].push(sample);
        self.counts.poses += 1;
        self.counts.poses_shed += shed_old(&mut self.poses[s], t - POSE_WINDOW_S);
    }

    /// Frames waiting for their partner beyond [`MAX_UNPAIRED`] will not be solved: the
    /// oldest are shed, counted.
    pub(super) fn shed_unpaired(&mut self) {
        let before = self.pending.len();
        while self.pending.len() > MAX_UNPAIRED {
            self.pending.pop_first();
        }
        let shed = before - self.pending.len();
        if shed > 0 {
            self.counts.unpaired_shed += shed as u64;
            if let Some(sh) = &mut self.shared {
                let fpc = self.ds.meta.frames_per_cycle.max(1);
                let pending = &self.pending;
                sh.raw
                    .retain(|&(_, f), _| pending.contains_key(&(f / fpc, f % fpc)));
            }
        }
    }
}

/// Sheds the samples of `list` before `cut` (a little late: only once the oldest is a
/// second past it, so that the list is not shifted on every sample) and any beyond
/// [`MAX_POSES`]; returns how many.
fn shed_old(list: &mut Vec<PoseSample>, cut: f64) -> u64 {
    let mut n = 0;
    if list.first().is_some_and(|p| p.timestamp_s < cut - 1.0) {
        n = list.partition_point(|p| p.timestamp_s < cut);
    }
    if list.len() - n > MAX_POSES + MAX_POSES / 8 {
        n = list.len() - MAX_POSES;
    }
    list.drain(..n);
    n as u64
}

/// Keeps the history's newest phases, at most `keep` of them and whole cycles (the
/// oldest cycle partly kept is shed too); returns the phases shed.
pub(super) fn trim_history(
    frames: &mut Vec<FrameMarkers>,
    phases: &mut Vec<PhaseResult>,
    keep: usize,
) -> u64 {
    if phases.len() <= keep {
        return 0;
    }
    let mut cycles: Vec<u32> = phases.iter().map(|p| p.cycle).collect();
    cycles.sort_unstable();
    // The cycle of the oldest phase kept, moved on to the next whole cycle.
    let cut = cycles[phases.len() - keep - 1];
    let before = phases.len();
    let old = std::mem::take(frames);
    let mut old: Vec<Option<FrameMarkers>> = old.into_iter().map(Some).collect();
    phases.retain(|p| p.cycle > cut);
    for p in phases.iter_mut() {
        for f in p.frames.iter_mut() {
            *f = f.and_then(|i| old.get_mut(i)?.take()).map(|fm| {
                frames.push(fm);
                frames.len() - 1
            });
        }
    }
    (before - phases.len()) as u64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;

    fn sample(t: f64) -> PoseSample {
        PoseSample {
            timestamp_s: t,
            pose: Pose::from_ndi([1.0, 0.0, 0.0, 0.0], [0.0; 3]),
            ndi_quaternion: [1.0, 0.0, 0.0, 0.0],
            line: 0,
        }
    }

    #[test]
    fn old_samples_are_shed_late_and_the_count_is_capped() {
        let mut list: Vec<PoseSample> = (0..100).map(|k| sample(k as f64 * 0.1)).collect();
        // The oldest is not yet a second past the cut: nothing moves.
        assert_eq!(shed_old(&mut list, 0.5), 0);
        assert_eq!(shed_old(&mut list, 2.0), 20);
        assert_eq!(list[0].timestamp_s, 2.0);
        let mut many: Vec<PoseSample> = (0..MAX_POSES + MAX_POSES / 8 + 1)
            .map(|k| sample(k as f64))
            .collect();
        assert_eq!(
            shed_old(&mut many, f64::NEG_INFINITY),
            (MAX_POSES / 8 + 1) as u64
        );
        assert_eq!(many.len(), MAX_POSES);
    }

    #[test]
    fn the_history_keeps_whole_newest_cycles() {
        let fm = |frame: u32| FrameMarkers {
            sequence: 1,
            frame,
            image_to_bracket: nalgebra::Matrix4::identity(),
            markers: vec![Some([frame as f64, 0.0])],
            detected: 1,
        };
        let mut frames = Vec::new();
        let mut phases = Vec::new();
        for cycle in 0..5u32 {
            for phase in 0..3u32 {
                frames.push(fm(cycle * 3 + phase));
                phases.push(PhaseResult {
                    cycle,
                    phase,
                    frames: [Some(frames.len() - 1), None],
                    solution: None,
                });
            }
        }
        // Keep 7 phases: cycles 3 and 4 whole (6), cycle 2 partly kept is shed too.
        assert_eq!(trim_history(&mut frames, &mut phases, 7), 9);
        assert_eq!(phases.len(), 6);
        assert!(phases.iter().all(|p| p.cycle >= 3));
        for p in &phases {
            let f = &frames[p.frames[0].expect("frame")];
            assert_eq!(
                f.frame,
                p.cycle * 3 + p.phase,
                "indices follow their frames"
            );
        }
        assert_eq!(frames.len(), 6);
    }
}
