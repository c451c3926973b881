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
    assign_frame, frame_chain, phase_observations, Calibration, CalibrationConfig, FrameMarkers,
    PhaseResult,
};
use crate::detect::markers::Detection;
use crate::geometry::{check_quaternion, Pose, QuatCheck};
use crate::image::GrayView;
use crate::recording::{pose_at, Dataset, DatasetMeta, PoseSample};
use crate::solve::SolverConfig;

mod cycle;

use super::output::{LiveCounts, LiveCycle, LiveOutput, LivePhase, Reject};

/// Frames of one sequence that may wait for their tracker sample (20 s at 30 fps).
pub const MAX_WAITING: usize = 600;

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
    last_frame: [Option<u32>; 2],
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
    pub fn new(meta: DatasetMeta, config: CalibrationConfig) -> Self {
        LiveEngine {
            ds: Dataset {
                root: None,
                meta,
                frames: Vec::new(),
                poses: [Vec::new(), Vec::new()],
                truth: None,
                warnings: Vec::new(),
            },
            solver: config.solver(),
            config,
            poses: [Vec::new(), Vec::new()],
            last_frame: [None; 2],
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

    /// Waits for the estimation under way, if any, and returns its cycle's result (at the
    /// end of a run).
    pub fn flush(&mut self) -> Vec<LiveOutput> {
        self.join_worker()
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
        Some(Calibration {
            config: self.config,
            frames: frames.clone(),
            phases,
            evaluation,
            truth,
            backend: self.used.clone(),
            estimated: self.shared_latest().cloned(),
            warnings: uncertainty
                .iter()
                .flat_map(|u| u.warnings.clone())
                .collect(),
            uncertainty,
        })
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
        let finite = t.is_finite() && translation.iter().all(|v| v.is_finite());
        if let (false, _) | (_, QuatCheck::Reject(_)) = (finite, check_quaternion(q)) {
            let norm = q.iter().map(|c| c * c).sum::<f64>().sqrt();
            return self.rejected(Reject::Pose {
                sequence: seq,
                t,
                norm,
            });
        }
        if let Some(prev) = self.poses[s].last() {
            if t < prev.timestamp_s {
                let previous = prev.timestamp_s;
                return self.rejected(Reject::Backwards {
                    sequence: seq,
                    t,
                    previous,
                });
            }
        }
        let sample = PoseSample {
            timestamp_s: t,
            pose: Pose::from_ndi(q, translation),
            ndi_quaternion: q,
            line: 0,
        };
        if let Some(sh) = &mut self.shared {
            sh.poses[s].push(sample);
        }
        self.poses[s].push(sample);
        self.counts.poses += 1;
        Ok(self.drain(s))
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
        if let Some(previous) = self.last_frame[s] {
            if frame <= previous {
                return self.rejected(Reject::Order {
                    sequence: seq,
                    frame,
                    previous,
                });
            }
        }
        self.last_frame[s] = Some(frame);
        let backend = Backend::from(self.gpu.as_ref());
        let (detections, failed) = detect_frame_on(&self.config, &self.ds.meta, seq, img, backend);
        let mut out = Vec::new();
        if let Some(why) = failed {
            out.push(self.gpu_failed(format!("sequence {seq} frame {frame}: {why}")));
        }
        self.counts.frames += 1;
        self.waiting[s].push_back(Waiting {
            frame,
            t,
            detections,
        });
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
            if latest.is_none_or(|l| l < w.t - lag) {
                break;
            }
            let Some(w) = self.waiting[s].pop_front() else {
                break;
            };
            let seq = s as u8 + 1;
            let at = crate::recording::whole_ns(w.t - lag);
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
        let last_t = self.last_t[s] - reach;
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
        // its frames are chained with what is in use.
        let mut frames = frames;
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
                    let at = crate::recording::whole_ns(t - crate::recording::whole_ns(lag));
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
        let obs = phase_observations(&self.ds.meta, [frames[0].as_ref(), frames[1].as_ref()]);
        let key = cycle * fpc + phase;
        let backend = Backend::from(self.gpu.as_ref());
        let (solution, failed) = solve_phase_on(&self.solver, key, &obs, backend);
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
