//! The end of a live cycle: its CR/TRE, and the refresh of the shared estimates on a
//! worker thread from the last [`super::ESTIMATION_CYCLES`] cycles, applied from a later
//! cycle's first phase; the end of a run ([`LiveEngine::flush`]).

use super::{LiveEngine, ESTIMATION_CYCLES};
use crate::calibrate::estimate::{FrameInput, PhaseInput, Problem};
use crate::calibrate::{frame_chain, FrameMarkers, PhaseResult};
use crate::live::output::{LiveCycle, LiveOutput};
use crate::recording::pose_at;

impl LiveEngine {
    /// The cycle's CR/TRE; the first complete cycle is kept as the cross-cycle reference,
    /// every other is dropped once reported. With the shared parameters estimated, their
    /// refresh starts on a worker and the cycle's output comes with it ([`Self::poll`]).
    pub(super) fn finish_cycle(&mut self, cycle: u32) -> Vec<LiveOutput> {
        self.counts.cycles += 1;
        let mode = self.config.rotation;
        let first = *self.first_cycle.get_or_insert(cycle);
        let own = self.cycles.get(&cycle);
        let solved = own.map_or(0, |c| {
            c.phases.iter().filter(|p| p.solution.is_some()).count()
        });
        let lopo = own.and_then(|c| {
            crate::calibrate::evaluate(&self.ds, &c.frames, &c.phases, mode).leave_one_phase_out
        });
        let cross = match (self.cycles.get(&first), own) {
            (Some(a), Some(b)) if first != cycle => {
                // Both cycles' frames in one list, the later cycle's indices shifted.
                let mut frames = a.frames.clone();
                let shift = frames.len();
                frames.extend(b.frames.iter().cloned());
                let mut phases = a.phases.clone();
                phases.extend(b.phases.iter().map(|p| PhaseResult {
                    frames: p.frames.map(|i| i.map(|i| i + shift)),
                    ..p.clone()
                }));
                crate::calibrate::evaluate(&self.ds, &frames, &phases, mode).cross_cycle
            }
            _ => None,
        };
        if let Some(st) = self.cycles.get_mut(&cycle) {
            st.reported = true;
        }
        // Only the reference cycle is kept once reported; half-filled phases of finished
        // cycles will not fill now.
        self.cycles.retain(|&c, st| c == first || !st.reported);
        self.pending.retain(|&(c, _), _| c > cycle);
        let fpc = self.ds.meta.frames_per_cycle.max(1);
        if let Some(sh) = &mut self.shared {
            sh.raw.retain(|&(_, f), _| f / fpc > cycle);
        }
        let live = LiveCycle {
            cycle,
            solved,
            leave_one_phase_out: lopo,
            cross_cycle: cross,
            estimated: None,
        };
        if self.shared.is_none() {
            return vec![LiveOutput::Cycle(Box::new(live))];
        }
        // One estimation at a time: an earlier one still running is collected first.
        let mut out = self.join_worker();
        self.estimate_shared(cycle, live);
        out.extend(self.poll());
        out
    }

    /// Starts refreshing the shared parameters from the window's cycles on a worker
    /// thread (the per-frame path does no extra work).
    fn estimate_shared(&mut self, cycle: u32, live: LiveCycle) {
        let meta = self.ds.meta.clone();
        let (rotation, fitness) = (self.config.rotation, self.config.fitness);
        let Some(sh) = &mut self.shared else { return };
        // The window: the last cycles up to this one; its tracker samples from a second
        // before its first frame.
        let keep_from = cycle.saturating_sub(ESTIMATION_CYCLES as u32 - 1);
        while sh.window.front().is_some_and(|p| p.cycle < keep_from) {
            sh.window.pop_front();
        }
        let t0 = sh
            .window
            .iter()
            .flat_map(|p| p.frames.iter().flatten().map(|f| f.timestamp_s))
            .fold(f64::INFINITY, f64::min);
        // Frames waiting for their phase need their samples too.
        let t_pending = sh.raw.values().map(|r| r.0).fold(f64::INFINITY, f64::min);
        let cut = t0.min(t_pending) - 1.0 - meta.tracker_lag_s.abs();
        for list in &mut sh.poses {
            let n = list.partition_point(|p| p.timestamp_s < cut);
            list.drain(..n);
        }
        let mut frames: Vec<FrameInput> = Vec::new();
        let mut phases: Vec<PhaseInput> = Vec::new();
        for p in sh.window.iter().filter(|p| p.cycle <= cycle) {
            let mut idx = [None, None];
            for (k, f) in p.frames.iter().enumerate() {
                if let Some(f) = f {
                    idx[k] = Some(frames.len());
                    frames.push(f.clone());
                }
            }
            phases.push(PhaseInput {
                frames: idx,
                params: p.params.clone(),
            });
        }
        let poses = sh.poses.clone();
        let mode = sh.mode;
        let handle = std::thread::spawn(move || {
            // One core: the other stays with the frames arriving meanwhile.
            crate::par::serial(|| {
                let problem = Problem::new(&meta, &poses, &frames, phases, rotation, fitness);
                crate::calibrate::estimate::estimate(&problem, mode).0
            })
        });
        sh.worker = Some((cycle, live, handle));
    }

    pub(super) fn join_worker(&mut self) -> Vec<LiveOutput> {
        let Some(sh) = &mut self.shared else {
            return Vec::new();
        };
        let Some((c, mut cyc, handle)) = sh.worker.take() else {
            return Vec::new();
        };
        match handle.join() {
            Ok(est) => {
                cyc.estimated = Some(est.clone());
                sh.latest = Some(est.clone());
                sh.ready = Some((c, est));
            }
            Err(_) => {
                // A failed estimation changes nothing: the engine keeps its estimates.
            }
        }
        vec![LiveOutput::Cycle(Box::new(cyc))]
    }

    /// The shared parameters in use for a phase of `cycle`: an estimate from an earlier
    /// cycle is taken up (its worker joined first if still running, its cycle's output
    /// added to `out`), and the phase's frames are chained and offset with what is in
    /// use. Returns the frames as detected, for the estimation's window.
    pub(super) fn apply_shared(
        &mut self,
        cycle: u32,
        frames: &mut [Option<FrameMarkers>; 2],
        out: &mut Vec<LiveOutput>,
    ) -> [Option<FrameInput>; 2] {
        let mut raw: [Option<FrameInput>; 2] = [None, None];
        if self.shared.is_some() {
            if self
                .shared
                .as_ref()
                .and_then(|s| s.worker.as_ref())
                .is_some_and(|w| w.0 < cycle)
            {
                out.extend(self.join_worker());
            }
            let meta = &self.ds.meta;
            if let Some(sh) = &mut self.shared {
                if sh.ready.as_ref().is_some_and(|r| r.0 < cycle) {
                    if let Some((_, est)) = sh.ready.take() {
                        sh.applied = est.applied();
                    }
                }
                let [offset, lag] = sh.applied;
                let dv = offset / meta.image.mm_per_px[1];
                for (k, f) in frames.iter_mut().enumerate() {
                    let Some(fm) = f else { continue };
                    let Some((t, markers)) = sh.raw.remove(&(fm.sequence, fm.frame)) else {
                        continue;
                    };
                    let at = crate::recording::whole_ns(
                        meta.tracker_time(t) - crate::recording::whole_ns(lag),
                    );
                    if let Ok(pose) = pose_at(&sh.poses[k], at, meta.max_pose_gap_s) {
                        fm.image_to_bracket =
                            frame_chain(meta, fm.sequence, fm.frame, &pose).image_to_bracket;
                    }
                    fm.markers = markers
                        .iter()
                        .map(|m| m.map(|[u, v]| [u, v + dv]))
                        .collect();
                    raw[k] = Some(FrameInput {
                        sequence: fm.sequence,
                        timestamp_s: t,
                        markers,
                    });
                }
            }
        }
        raw
    }

    /// Waits for the estimation under way, if any, and returns its cycle's result (at the
    /// end of a run).
    pub fn flush(&mut self) -> Vec<LiveOutput> {
        // What was held for the next value, which did not come: taken now.
        let mut out = Vec::new();
        for s in 0..2 {
            if self.pose_order[s].release().is_some() {
                if let Some(p) = self.held_pose[s].take() {
                    self.take_pose(s, p);
                }
            }
            if self.frame_order[s].release().is_some() {
                if let Some(w) = self.held_frame[s].take() {
                    self.waiting[s].push_back(w);
                }
            }
            out.extend(self.drain(s));
        }
        out.extend(self.join_worker());
        out
    }
}
