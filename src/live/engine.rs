//! The live engine's core, free of any transport: tracker samples and frames go in as
//! they arrive, each breathing phase is recalibrated as soon as both sequences have its
//! frame, and each completed cycle's CR/TRE comes out. `sonocal serve` feeds it from
//! iceoryx2 shared memory; the tests feed it directly.
//!
//! Uses the calibration's stages and backends ([`crate::calibrate`]) and the recording;
//! no transport. A cycle's end is `engine/cycle.rs`; what comes out is [`super::output`].
//!
//! Same answers as offline: a frame waits until a tracker sample at or after its
//! timestamp has arrived, so its pose is interpolated between the same two samples
//! `calibrate` uses; identities follow the same sequence's previous frame as
//! [`assign_identities`](crate::calibrate::assign_identities) does; each phase is solved
//! by the same [`crate::solve::solve`] with the same phase key. Bad input — an unknown
//! sequence, impossible dimensions, a non-finite or non-unit pose, timestamps going
//! backwards, a frame index not after the previous one — is rejected with a reason and
//! counted; nothing panics and the engine keeps its state.

use std::collections::{BTreeMap, VecDeque};

use crate::calibrate::backend::{
    detect_frame_on, solve_phase_on, Backend, BackendUsed, GpuBackend,
};
use crate::calibrate::estimate::{EstimateMode, Estimated, FrameInput};
use crate::calibrate::{
    assign_frame, frame_chain, phase_observations, CalibrationConfig, FrameMarkers, PhaseResult,
};
use crate::detect::markers::Detection;
use crate::geometry::{check_quaternion, Pose, QuatCheck};
use crate::image::GrayView;
use crate::recording::{pose_at, Dataset, DatasetMeta, PoseSample};
use crate::solve::SolverConfig;

pub(super) mod bounds;
mod cycle;

use bounds::trim_history;
pub use bounds::{
    MAX_ESTIMATION_POSES, MAX_HISTORY_CYCLES, MAX_POSES, MAX_UNPAIRED, MAX_WAITING, POSE_WINDOW_S,
};

use super::order::{FrameStamp, Order, Settled, Verdict};
use super::output::{LiveCounts, LiveCycle, LiveOutput, LivePhase, Reject};

#[derive(Debug)]
struct Waiting {
    frame: u32,
    t: f64,
    detections: Vec<Detection>,
}

/// Cycles the live estimation of the shared parameters looks back over.
pub const ESTIMATION_CYCLES: usize = 8;

/// A frame's time and identified markers as detected (before the offset).
type RawFrame = (f64, Vec<Option<[f64; 2]>>);

/// A solved phase as the live estimation keeps it: its raw frames and rotation.
#[derive(Debug, Clone)]
struct WindowPhase {
    cycle: u32,
    frames: [Option<FrameInput>; 2],
    params: Vec<f64>,
}

/// The shared parameters, estimated live (see [`LiveEngine::estimate_shared`]).
#[derive(Debug)]
struct SharedState {
    mode: EstimateMode,
    /// In use: applied to every phase solved from now on.
    applied: [f64; 2],
    /// The last cycles' solved phases, oldest first.
    window: VecDeque<WindowPhase>,
    /// Tracker samples since the window's oldest frame.
    poses: [Vec<PoseSample>; 2],
    /// Raw detections of frames placed and not yet solved.
    raw: BTreeMap<(u8, u32), RawFrame>,
    /// The estimation under way: the cycle it closes, that cycle's output, the worker.
    worker: Option<(u32, LiveCycle, std::thread::JoinHandle<Estimated>)>,
    /// A finished estimate, applied from the first phase of a later cycle.
    ready: Option<(u32, Estimated)>,
    latest: Option<Estimated>,
}

#[derive(Debug, Default)]
struct CycleState {
    frames: Vec<FrameMarkers>,
    phases: Vec<PhaseResult>,
    reported: bool,
}

/// The live engine (see the module docs).
#[derive(Debug)]
pub struct LiveEngine {
    /// A dataset holding only the metadata, for the shared evaluation code.
    ds: Dataset,
    config: CalibrationConfig,
    solver: SolverConfig,
    poses: [Vec<PoseSample>; 2],
    /// Each sequence's tracker times and frames in order, a wild value held until the
    /// next says what it was ([`super::order`]); what is held waits beside it.
    pose_order: [Order<f64>; 2],
    held_pose: [Option<PoseSample>; 2],
    frame_order: [Order<FrameStamp>; 2],
    held_frame: [Option<Waiting>; 2],
    /// Timestamp of each sequence's last frame given its pose.
    last_t: [f64; 2],
    waiting: [VecDeque<Waiting>; 2],
    last: [Option<FrameMarkers>; 2],
    pending: BTreeMap<(u32, u32), [Option<FrameMarkers>; 2]>,
    cycles: BTreeMap<u32, CycleState>,
    first_cycle: Option<u32>,
    /// Every phase and its frames, when kept ([`LiveEngine::keep_history`]).
    history: Option<(Vec<FrameMarkers>, Vec<PhaseResult>)>,
    /// Detection and the swarm run here when set ([`LiveEngine::use_gpu`]).
    gpu: Option<GpuBackend>,
    used: BackendUsed,
    /// The shared parameters' live estimation, when the configuration asks for it.
    shared: Option<SharedState>,
    pub counts: LiveCounts,
}

fn sequence_index(sequence: u32) -> Result<usize, Reject> {
    match sequence {
        1 | 2 => Ok(sequence as usize - 1),
        s => Err(Reject::Sequence(s)),
    }
}

impl LiveEngine {
    /// Whether the live engine can calibrate a rig of this geometry: it phases frames by
    /// their index (a breath found in the motion or a signal needs the whole breath first,
    /// and is offline's for now: docs/model.md, "The breath").
    pub fn supports(meta: &DatasetMeta) -> Result<(), String> {
        match meta.breathing {
            crate::recording::PhaseRule::Index => Ok(()),
            ref rule => Err(format!(
                "breathing.phase {:?}: the live engine phases frames by their index only (phase = frame mod frames_per_cycle); calibrate the recording offline, or use \"index\"",
                rule.name()
            )),
        }
    }

    pub fn new(meta: DatasetMeta, config: CalibrationConfig) -> Self {
        let period = if meta.fps > 0.0 { 1.0 / meta.fps } else { 0.1 };
        let frame_limit = FrameStamp {
            index: meta.frames_per_cycle.max(1),
            t: period,
        };
        let pose_limit = meta.max_pose_gap_s;
        LiveEngine {
            ds: Dataset {
                root: None,
                meta,
                frames: Vec::new(),
                poses: [Vec::new(), Vec::new()],
                truth: None,
                warnings: Vec::new(),
                frames_left_out: 0,
            },
            solver: config.solver(),
            config,
            poses: [Vec::new(), Vec::new()],
            pose_order: [Order::new(pose_limit), Order::new(pose_limit)],
            held_pose: [None, None],
            frame_order: [Order::new(frame_limit), Order::new(frame_limit)],
            held_frame: [None, None],
            last_t: [f64::NEG_INFINITY; 2],
            waiting: [VecDeque::new(), VecDeque::new()],
            last: [None, None],
            pending: BTreeMap::new(),
            cycles: BTreeMap::new(),
            first_cycle: None,
            history: None,
            gpu: None,
            used: BackendUsed::cpu(),
            shared: (config.estimate != EstimateMode::None
                && config.detector == crate::detect::markers::Detector::Markers)
                .then(|| SharedState {
                    mode: config.estimate,
                    applied: [0.0, 0.0],
                    window: VecDeque::new(),
                    poses: [Vec::new(), Vec::new()],
                    raw: BTreeMap::new(),
                    worker: None,
                    ready: None,
                    latest: None,
                }),
            counts: LiveCounts::default(),
        }
    }

    /// The shared parameters (offset mm, lag s) applied to phases solved from now on.
    pub fn shared_applied(&self) -> [f64; 2] {
        self.shared.as_ref().map_or([0.0, 0.0], |s| s.applied)
    }

    /// The latest refreshed estimate of the shared parameters.
    pub fn shared_latest(&self) -> Option<&Estimated> {
        self.shared.as_ref().and_then(|s| s.latest.as_ref())
    }

    /// Cycle results whose estimation has finished meanwhile (call between inputs; an
    /// estimate is applied from the first phase of a later cycle whichever way it is
    /// collected).
    pub fn poll(&mut self) -> Vec<LiveOutput> {
        let finished = self
            .shared
            .as_ref()
            .and_then(|s| s.worker.as_ref())
            .is_some_and(|w| w.2.is_finished());
        if finished {
            self.join_worker()
        } else {
            Vec::new()
        }
    }

    /// Detect each frame and solve each phase's swarm on `gpu` (the identities, the chain
    /// and the refinement stay on the CPU in f64, as offline). A GPU error does that
    /// frame's or phase's work on the CPU, reports a [`LiveOutput::Fallback`], and the
    /// engine continues on the CPU.
    pub fn use_gpu(&mut self, gpu: GpuBackend) {
        self.used = BackendUsed {
            name: "gpu",
            adapter: Some(gpu.ctx.describe()),
            fallback: None,
            stages: vec![self.config.detector.name(), "swarm"],
        };
        self.gpu = Some(gpu);
    }

    /// Where the work ran (and, after a GPU failure, why it no longer runs there).
    pub fn backend(&self) -> &BackendUsed {
        &self.used
    }

    /// Records a GPU failure: the engine goes on on the CPU.
    fn gpu_failed(&mut self, why: String) -> LiveOutput {
        self.gpu = None;
        let why = format!("{why}; the engine continues on the CPU");
        self.used.fallback = Some(why.clone());
        LiveOutput::Fallback(why)
    }

    pub fn meta(&self) -> &DatasetMeta {
        &self.ds.meta
    }

    pub fn config(&self) -> &CalibrationConfig {
        &self.config
    }

    /// The metadata-only dataset the engine evaluates with.
    pub fn dataset(&self) -> &Dataset {
        &self.ds
    }

    fn rejected<T>(&mut self, r: Reject) -> Result<T, Reject> {
        self.counts.rejected += 1;
        Err(r)
    }

    /// A tracker sample: NDI quaternion `(w, x, y, z)` and translation in mm.
    pub fn on_pose(
        &mut self,
        sequence: u32,
        t: f64,
        q: [f64; 4],
        translation: [f64; 3],
    ) -> Result<Vec<LiveOutput>, Reject> {
        let s = match sequence_index(sequence) {
            Ok(s) => s,
            Err(r) => return self.rejected(r),
        };
        let seq = s as u8 + 1;
        let t = crate::recording::whole_ns(t);
        // The checks `calibrate` makes of poses.csv: a finite time, a unit quaternion,
        // a translation within reach.
        let why = if !t.is_finite() {
            Some("its timestamp is not finite".to_string())
        } else if let QuatCheck::Reject(n) = check_quaternion(q) {
            Some(format!(
                "its quaternion norm {} is more than 0.05 from 1",
                crate::error::shown_number(n)
            ))
        } else {
            crate::geometry::check_translation(translation).err()
        };
        if let Some(why) = why {
            return self.rejected(Reject::Pose {
                sequence: seq,
                t,
                why,
            });
        }
        let sample = PoseSample {
            timestamp_s: t,
            pose: Pose::from_ndi(q, translation),
            ndi_quaternion: q,
            line: 0,
        };
        let checked = self.pose_order[s].check(t);
        let mut out = Vec::new();
        match checked.settled {
            Some(Settled::Confirmed(_)) => {
                if let Some(h) = self.held_pose[s].take() {
                    self.take_pose(s, h);
                }
            }
            Some(Settled::Wild(h)) => {
                self.held_pose[s] = None;
                self.counts.rejected += 1;
                out.push(LiveOutput::Rejected(Reject::Wild {
                    sequence: seq,
                    what: format!("tracker sample at {h} s"),
                    next: format!("{t} s"),
                }));
            }
            None => {}
        }
        match checked.verdict {
            Verdict::Take => self.take_pose(s, sample),
            Verdict::Hold => self.held_pose[s] = Some(sample),
            Verdict::Back { last } => {
                return self.rejected(Reject::Backwards {
                    sequence: seq,
                    t,
                    previous: last,
                });
            }
        }
        out.extend(self.drain(s));
        Ok(out)
    }

    /// A frame, its pixels read in place. Detection runs now; the phase is solved as soon
    /// as the frame's pose can be interpolated and the other sequence's frame is there.
    pub fn on_frame(
        &mut self,
        sequence: u32,
        frame: u32,
        t: f64,
        img: GrayView<'_>,
    ) -> Result<Vec<LiveOutput>, Reject> {
        let s = match sequence_index(sequence) {
            Ok(s) => s,
            Err(r) => return self.rejected(r),
        };
        let seq = s as u8 + 1;
        let g = &self.ds.meta.image;
        let (want_w, want_h) = (g.width as usize, g.height as usize);
        if img.width != want_w || img.height != want_h || img.data.len() != want_w * want_h {
            let (width, height) = (img.width, img.height);
            return self.rejected(Reject::Size {
                sequence: seq,
                frame,
                width,
                height,
                want_w,
                want_h,
            });
        }
        if !t.is_finite() {
            return self.rejected(Reject::NoPose {
                sequence: seq,
                frame,
                msg: "timestamp is not finite".into(),
            });
        }
        let stamp = FrameStamp { index: frame, t };
        let checked = self.frame_order[s].check(stamp);
        let mut out = Vec::new();
        match checked.settled {
            Some(Settled::Confirmed(_)) => {
                if let Some(h) = self.held_frame[s].take() {
                    self.waiting[s].push_back(h);
                }
            }
            Some(Settled::Wild(h)) => {
                self.held_frame[s] = None;
                self.counts.rejected += 1;
                out.push(LiveOutput::Rejected(Reject::Wild {
                    sequence: seq,
                    what: format!("frame {} at {} s", h.index, h.t),
                    next: format!("frame {frame} at {t} s"),
                }));
            }
            None => {}
        }
        if let Verdict::Back { last } = checked.verdict {
            return self.rejected(if frame <= last.index {
                Reject::Order {
                    sequence: seq,
                    frame,
                    previous: last.index,
                }
            } else {
                Reject::Backwards {
                    sequence: seq,
                    t,
                    previous: last.t,
                }
            });
        }
        let backend = Backend::from(self.gpu.as_ref());
        let (detections, failed) = detect_frame_on(&self.config, &self.ds.meta, seq, img, backend);
        if let Some(why) = failed {
            out.push(self.gpu_failed(format!("sequence {seq} frame {frame}: {why}")));
        }
        self.counts.frames += 1;
        let w = Waiting {
            frame,
            t,
            detections,
        };
        if checked.verdict == Verdict::Hold {
            self.held_frame[s] = Some(w);
            return Ok(out);
        }
        self.waiting[s].push_back(w);
        // No tracker for this long: the oldest frames cannot wait any more.
        while self.waiting[s].len() > MAX_WAITING {
            if let Some(w) = self.waiting[s].pop_front() {
                self.counts.rejected += 1;
                out.push(LiveOutput::Rejected(Reject::NoPose {
                    sequence: seq,
                    frame: w.frame,
                    msg: format!(
                        "no tracker sample at or after it while {MAX_WAITING} later frames arrived"
                    ),
                }));
            }
        }
        out.extend(self.drain(s));
        Ok(out)
    }

    /// Frames of sequence `s` whose pose is now known, in order.
    fn drain(&mut self, s: usize) -> Vec<LiveOutput> {
        let mut out = Vec::new();
        let latest = self.poses[s].last().map(|p| p.timestamp_s);
        // A frame stamped `t` was taken at tracker time `t − L` (the lag in use).
        let lag = crate::recording::whole_ns(self.shared_applied()[1]);
        while let Some(w) = self.waiting[s].front() {
            if latest.is_none_or(|l| l < self.ds.meta.tracker_time(w.t) - lag) {
                break;
            }
            let Some(w) = self.waiting[s].pop_front() else {
                break;
            };
            let seq = s as u8 + 1;
            let at = crate::recording::whole_ns(self.ds.meta.tracker_time(w.t) - lag);
            let pose = match pose_at(&self.poses[s], at, self.ds.meta.max_pose_gap_s) {
                Ok(p) => p,
                Err(msg) => {
                    self.counts.rejected += 1;
                    out.push(LiveOutput::Rejected(Reject::NoPose {
                        sequence: seq,
                        frame: w.frame,
                        msg,
                    }));
                    continue;
                }
            };
            self.last_t[s] = at;
            let mut fm = frame_chain(&self.ds.meta, seq, w.frame, &pose);
            assign_frame(
                &self.ds.meta,
                &mut fm,
                &w.detections,
                self.last[s].as_ref(),
                self.config.detector,
            );
            self.last[s] = Some(fm.clone());
            if let Some(sh) = &mut self.shared {
                sh.raw.insert((seq, w.frame), (w.t, fm.markers.clone()));
            }
            out.extend(self.place(fm));
        }
        // Frames come in order, so a later frame's bracket starts at or after the last
        // sample before the last placed frame: older samples are dropped — but for the
        // lag's search range, which a refreshed lag may move the next frame back by.
        let reach = if self.shared.is_some() {
            2.0 * crate::calibrate::estimate::LAG_BOUND_S
        } else {
            0.0
        };
        // A given lag moves every frame's tracker time by itself.
        let last_t = self.last_t[s] - reach - self.ds.meta.tracker_lag_s.abs();
        let cut = self.poses[s].partition_point(|p| p.timestamp_s < last_t);
        if cut > 1 {
            self.poses[s].drain(..cut - 1);
        }
        out
    }

    /// Files a frame under its phase; solves the phase when both frames are there.
    fn place(&mut self, fm: FrameMarkers) -> Vec<LiveOutput> {
        let fpc = self.ds.meta.frames_per_cycle.max(1);
        let key = (fm.frame / fpc, fm.frame % fpc);
        let s = fm.sequence as usize - 1;
        let slot = self.pending.entry(key).or_default();
        slot[s] = Some(fm);
        if slot.iter().any(Option::is_none) {
            self.shed_unpaired();
            return Vec::new();
        }
        let Some(frames) = self.pending.remove(&key) else {
            return Vec::new();
        };
        // A phase of a later cycle: earlier cycles still open will not get more phases.
        let mut out: Vec<LiveOutput> = Vec::new();
        let open: Vec<u32> = self
            .cycles
            .iter()
            .filter(|(&c, st)| c < key.0 && !st.reported)
            .map(|(&c, _)| c)
            .collect();
        for c in open {
            out.extend(self.finish_cycle(c));
        }
        out.extend(self.solve_phase(key, frames));
        out
    }

    fn solve_phase(
        &mut self,
        (cycle, phase): (u32, u32),
        frames: [Option<FrameMarkers>; 2],
    ) -> Vec<LiveOutput> {
        let fpc = self.ds.meta.frames_per_cycle.max(1);
        let mut out = Vec::new();
        // Estimates from an earlier cycle reach this phase (joined if still running), and
        // its frames are chained with what is in use (`engine/cycle.rs`).
        let mut frames = frames;
        let raw = self.apply_shared(cycle, &mut frames, &mut out);
        let obs = phase_observations(&self.ds.meta, [frames[0].as_ref(), frames[1].as_ref()]);
        let key = cycle * fpc + phase;
        let backend = Backend::from(self.gpu.as_ref());
        let (mut solution, failed) = solve_phase_on(&self.solver, key, &obs, backend);
        // As offline: a number that is not finite is never a result.
        if solution
            .as_ref()
            .is_some_and(|s| !(s.fitness.is_finite() && s.params.iter().all(|x| x.is_finite())))
        {
            solution = None;
            self.counts.rejected += 1;
            out.push(LiveOutput::Rejected(Reject::Phase {
                cycle,
                phase,
                msg: "the calibration gave a non-finite rotation or fitness (check dataset.json's geometry and the poses): not solved".into(),
            }));
        }
        if let (Some(sh), Some(sol)) = (&mut self.shared, &solution) {
            sh.window.push_back(WindowPhase {
                cycle,
                frames: raw,
                params: sol.params.clone(),
            });
        }
        if let Some(why) = failed {
            out.push(self.gpu_failed(format!("cycle {cycle} phase {phase}: {why}")));
        }
        self.counts.phases += 1;
        out.push(LiveOutput::Phase(Box::new(LivePhase {
            cycle,
            phase,
            frames: frames.clone(),
            solution: solution.clone(),
        })));
        if let Some((hf, hp)) = &mut self.history {
            let mut hidx = [None, None];
            for (s, f) in frames.iter().enumerate() {
                if let Some(f) = f {
                    hidx[s] = Some(hf.len());
                    hf.push(f.clone());
                }
            }
            hp.push(PhaseResult {
                cycle,
                phase,
                frames: hidx,
                solution: solution.clone(),
            });
            let max_phases = MAX_HISTORY_CYCLES * fpc as usize;
            if hp.len() > max_phases {
                self.counts.history_shed += trim_history(hf, hp, max_phases - max_phases / 10);
            }
        }
        let st = self.cycles.entry(cycle).or_default();
        let mut idx = [None, None];
        for (s, f) in frames.into_iter().enumerate() {
            if let Some(f) = f {
                idx[s] = Some(st.frames.len());
                st.frames.push(f);
            }
        }
        st.phases.push(PhaseResult {
            cycle,
            phase,
            frames: idx,
            solution,
        });
        if st.phases.len() as u32 == fpc {
            out.extend(self.finish_cycle(cycle));
        }
        out
    }
}
