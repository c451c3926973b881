//! The whole calibration on the CPU: markers in every frame → per-phase problems →
//! swarm + refinement → CR/TRE under both protocols → errors against truth.

use nalgebra::{Matrix4, Vector3};

pub mod backend;
pub mod estimate;
pub mod eval;
pub mod identity;
pub mod uncertainty;

pub use crate::calibrate::backend::{Backend, BackendUsed, GpuBackend, GpuKernels};
pub use crate::calibrate::estimate::apply::{estimate_and_apply, Applied};
use crate::calibrate::estimate::{EstimateMode, Estimated};
pub use crate::calibrate::eval::{
    evaluate, evaluate_truth, evaluate_with_intervals, Evaluation, MarkerRow, TruthEvaluation,
};
pub use crate::calibrate::identity::{
    assign_frame, assign_identities, select_curve, SPACING_TOLERANCE_MM,
};
use crate::detect::markers::{
    detect_markers, orb_markers, paper_orb_markers, Detection, Detector, MarkerParams,
    PAPER_ORB_FEATURES,
};
use crate::error::Result;
use crate::geometry::{
    bracket_point, bracket_to_breast, breast_rotation, image_to_bracket, RotationMode,
};
use crate::io::dataset::load_frame;
use crate::recording::Dataset;
use crate::rng::fold_seed;
use crate::solve::{
    self, FitnessMode, MarkerObservation, PhaseSolution, SolverConfig, SwarmConfig,
};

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

/// Detects the markers of every frame (on all cores), reading each frame's pixels once.
pub fn detect_frames(
    ds: &Dataset,
    config: &CalibrationConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<Vec<Detection>>> {
    crate::par::try_map(&ds.frames, |f| {
        let img = load_frame(ds, f)?;
        let d = detect_frame(config, &ds.meta, f.sequence, img.as_ref().into());
        progress();
        Ok(d)
    })
}

/// One frame's detections with `config`'s detector, the pixels read where they lie (the
/// ORB extraction copies them: its pyramid owns level 0).
pub fn detect_frame(
    config: &CalibrationConfig,
    meta: &crate::recording::DatasetMeta,
    sequence: u8,
    img: crate::image::GrayView<'_>,
) -> Vec<Detection> {
    let count = meta.markers(sequence).len();
    match config.detector {
        Detector::Markers => detect_markers(img, &MarkerParams::of(meta, count)),
        Detector::Orb => paper_orb_markers(&img.to_owned(), count, ORB_MERGE_PX),
    }
}

/// Every frame's detections and where they were made.
#[derive(Debug, Clone)]
pub struct Detections {
    /// Per frame of the dataset, in its order.
    pub frames: Vec<Vec<Detection>>,
    pub backend: BackendUsed,
}

/// Frames per GPU detection batch: both sequences of one 90-phase cycle.
pub const GPU_BATCH_FRAMES: usize = 180;

/// [`detect_frames`] on the chosen backend. On the GPU either detector runs in batches
/// of [`GPU_BATCH_FRAMES`] (frames decoded on all cores, uploaded once): the bright-sphere
/// detector in one submission per batch, the paper's ORB extraction in two (its
/// highlights are then merged on the CPU). A GPU error detects the whole dataset on the
/// CPU instead and says so.
pub fn detect_frames_on(
    ds: &Dataset,
    config: &CalibrationConfig,
    backend: Backend<'_>,
    progress: &(dyn Fn() + Sync),
) -> Result<Detections> {
    let cpu = |fallback: Option<String>| -> Result<Detections> {
        Ok(Detections {
            frames: detect_frames(ds, config, progress)?,
            backend: BackendUsed {
                fallback,
                ..BackendUsed::cpu()
            },
        })
    };
    let Backend::Gpu { ctx, kernels } = backend else {
        return cpu(None);
    };
    let mut out: Vec<Vec<Detection>> = Vec::with_capacity(ds.frames.len());
    let mut on_cpu = 0usize;
    for batch in ds.frames.chunks(GPU_BATCH_FRAMES) {
        let imgs = crate::par::try_map(batch, |f| load_frame(ds, f))?;
        let mut found: Vec<Vec<Detection>> = vec![Vec::new(); batch.len()];
        // One submission per marker count (the two curves normally have the same).
        let counts: std::collections::BTreeSet<usize> = batch
            .iter()
            .map(|f| ds.meta.markers(f.sequence).len())
            .collect();
        for count in counts {
            let idx: Vec<usize> = (0..batch.len())
                .filter(|&i| ds.meta.markers(batch[i].sequence).len() == count)
                .collect();
            let refs: Vec<&crate::image::GrayImage> =
                idx.iter().map(|&i| imgs[i].as_ref()).collect();
            let detected = match config.detector {
                Detector::Markers => {
                    let p = MarkerParams::of(&ds.meta, count);
                    (kernels.markers.detect(ctx, &refs, &p)).map(|b| (b.detections, b.on_cpu))
                }
                Detector::Orb => (kernels
                    .orb
                    .detect_and_compute(ctx, &refs, PAPER_ORB_FEATURES))
                .map(|b| {
                    let d = b
                        .results
                        .iter()
                        .map(|r| orb_markers(&r.keypoints, count, ORB_MERGE_PX));
                    (d.collect(), b.on_cpu)
                }),
            };
            match detected {
                Ok((dets, cpu_frames)) => {
                    on_cpu += cpu_frames.len();
                    for (&i, d) in idx.iter().zip(dets) {
                        found[i] = d;
                    }
                }
                Err(e) => {
                    return cpu(Some(format!(
                        "GPU {} detection failed ({e}); detected on the CPU instead",
                        config.detector.name()
                    )))
                }
            }
        }
        for d in found {
            out.push(d);
            progress();
        }
    }
    Ok(Detections {
        frames: out,
        backend: BackendUsed {
            name: "gpu",
            adapter: Some(ctx.describe()),
            fallback: (on_cpu > 0).then(|| {
                format!("{on_cpu} frames overflowed the GPU detector's slots and were detected on the CPU")
            }),
            stages: vec![config.detector.name()],
        },
    })
}

/// A frame's chain from its pose, no markers yet.
pub fn frame_chain(
    meta: &crate::recording::DatasetMeta,
    sequence: u8,
    frame: u32,
    pose: &crate::geometry::Pose,
) -> FrameMarkers {
    FrameMarkers {
        sequence,
        frame,
        image_to_bracket: image_to_bracket(&meta.image, pose, meta.bracket_origin_in_tracker_mm),
        markers: vec![None; meta.markers(sequence).len()],
        detected: 0,
    }
}

/// Frame `i` of the dataset with its pose-dependent chain and no markers yet.
pub(crate) fn frame_geometry(ds: &Dataset, i: usize) -> Result<FrameMarkers> {
    let f = &ds.frames[i];
    let pose = ds
        .pose_at(f.sequence, f.timestamp_s)
        .map_err(|msg| crate::Error::Frame {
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

#[derive(Debug, Clone)]
pub struct Calibration {
    pub config: CalibrationConfig,
    pub frames: Vec<FrameMarkers>,
    pub phases: Vec<PhaseResult>,
    pub evaluation: Evaluation,
    pub truth: Option<TruthEvaluation>,
    pub backend: BackendUsed,
    /// The shared parameters estimated from the recording (`None`: not asked for).
    pub estimated: Option<Estimated>,
    /// Each phase's rotation uncertainty and each marker's residuals (the bright-sphere
    /// detector only).
    pub uncertainty: Option<crate::calibrate::uncertainty::Uncertainty>,
    /// Findings about this calibration (dataset warnings are in the dataset).
    pub warnings: Vec<String>,
}

impl Calibration {
    /// The rotation block of `T_M'^M` of a solved phase.
    pub fn rotation(&self, p: &PhaseResult) -> Option<nalgebra::Matrix3<f64>> {
        p.solution
            .as_ref()
            .map(|s| breast_rotation(self.config.rotation, &s.params))
    }

    /// `T_I^M` of a solved phase for one sequence (1 or 2).
    pub fn image_to_breast(
        &self,
        ds: &Dataset,
        p: &PhaseResult,
        sequence: u8,
    ) -> Option<Matrix4<f64>> {
        let r = self.rotation(p)?;
        let fm = &self.frames[p.frames[sequence as usize - 1]?];
        Some(bracket_to_breast(&r, ds.meta.bracket_to_breast_translation_mm) * fm.image_to_bracket)
    }

    pub fn frames_short(&self) -> impl Iterator<Item = &FrameMarkers> {
        self.frames.iter().filter(|f| f.found() < f.markers.len())
    }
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
    meta: &crate::recording::DatasetMeta,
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

/// Groups frames into (cycle, phase), sorted.
fn group_phases(ds: &Dataset, frames: &[FrameMarkers]) -> Vec<PhaseResult> {
    let fpc = ds.meta.frames_per_cycle;
    let mut map: std::collections::BTreeMap<(u32, u32), [Option<usize>; 2]> = Default::default();
    for (i, f) in frames.iter().enumerate() {
        map.entry((f.frame / fpc, f.frame % fpc)).or_default()[f.sequence as usize - 1] = Some(i);
    }
    map.into_iter()
        .map(|((cycle, phase), frames)| PhaseResult {
            cycle,
            phase,
            frames,
            solution: None,
        })
        .collect()
}

/// Groups frames into (cycle, phase) and solves every phase on the CPU (on all cores).
pub fn solve_phases(
    ds: &Dataset,
    frames: &[FrameMarkers],
    config: &CalibrationConfig,
    progress: &(dyn Fn() + Sync),
) -> Vec<PhaseResult> {
    let fpc = ds.meta.frames_per_cycle;
    let mut phases = group_phases(ds, frames);
    let solver = config.solver();
    let solutions = crate::par::map(&phases, |p| {
        let solution = solve::solve(
            &solver,
            p.cycle * fpc + p.phase,
            &observations(ds, frames, p.frames),
        );
        progress();
        solution
    });
    for (p, s) in phases.iter_mut().zip(solutions) {
        p.solution = s;
    }
    phases
}

/// [`solve_phases`] with the swarm on the chosen backend. A GPU error falls back to the
/// CPU for this run, and the returned [`BackendUsed`] says so.
pub fn solve_phases_on(
    ds: &Dataset,
    frames: &[FrameMarkers],
    config: &CalibrationConfig,
    backend: Backend<'_>,
    progress: &(dyn Fn() + Sync),
) -> (Vec<PhaseResult>, BackendUsed) {
    let Backend::Gpu { ctx, kernels } = backend else {
        return (
            solve_phases(ds, frames, config, progress),
            BackendUsed::cpu(),
        );
    };
    let fpc = ds.meta.frames_per_cycle;
    let mut phases = group_phases(ds, frames);
    let solver = config.solver();
    let obs: Vec<Vec<MarkerObservation>> = phases
        .iter()
        .map(|p| observations(ds, frames, p.frames))
        .collect();
    let work: Vec<usize> = (0..phases.len()).filter(|&i| !obs[i].is_empty()).collect();
    let problems: Vec<(u32, crate::solve::fitness::SwarmProblem)> = work
        .iter()
        .map(|&i| {
            (
                phases[i].cycle * fpc + phases[i].phase,
                crate::solve::fitness::swarm_problem(&obs[i], config.fitness),
            )
        })
        .collect();
    match kernels
        .swarm
        .run(ctx, config.rotation, &config.swarm, solver.seed, &problems)
    {
        Ok(results) => {
            for (&i, r) in work.iter().zip(&results) {
                let key = phases[i].cycle * fpc + phases[i].phase;
                phases[i].solution = Some(crate::calibrate::backend::finish_swarm(
                    &solver, key, &obs[i], r,
                ));
                progress();
            }
            (
                phases,
                BackendUsed {
                    name: "gpu",
                    adapter: Some(ctx.describe()),
                    fallback: None,
                    stages: vec!["swarm"],
                },
            )
        }
        Err(e) => {
            let mut used = BackendUsed::cpu();
            used.fallback = Some(format!(
                "the GPU swarm failed ({e}); solved on the CPU instead"
            ));
            (solve_phases(ds, frames, config, progress), used)
        }
    }
}

/// Progress callbacks for the three long stages.
#[derive(Default)]
pub struct Progress<'a> {
    pub frame: Option<&'a (dyn Fn() + Sync)>,
    pub phase: Option<&'a (dyn Fn() + Sync)>,
}

impl std::fmt::Debug for Progress<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Progress")
    }
}

/// Runs the whole calibration on a dataset.
pub fn calibrate(
    ds: &Dataset,
    config: &CalibrationConfig,
    progress: &Progress<'_>,
) -> Result<Calibration> {
    calibrate_on(ds, config, Backend::Cpu, progress)
}

/// [`calibrate`] on the chosen backend.
pub fn calibrate_on(
    ds: &Dataset,
    config: &CalibrationConfig,
    backend: Backend<'_>,
    progress: &Progress<'_>,
) -> Result<Calibration> {
    let nop = || {};
    let detections = detect_frames_on(ds, config, backend, progress.frame.unwrap_or(&nop))?;
    calibrate_detected_on(ds, config, &detections, backend, progress)
}

/// One recalibration without the evaluation — detection, identities, the chain, every
/// phase solved and refined — as a live engine runs it per breath.
pub fn recalibrate(
    ds: &Dataset,
    config: &CalibrationConfig,
    backend: Backend<'_>,
) -> Result<(Vec<PhaseResult>, BackendUsed)> {
    let nop = || {};
    let d = detect_frames_on(ds, config, backend, &nop)?;
    let mut frames = assign_identities(ds, &d.frames, config.detector)?;
    let (mut phases, solved_by) = solve_phases_on(ds, &frames, config, backend, &nop);
    let mut warnings = Vec::new();
    estimate_and_apply(ds, &mut frames, &mut phases, config, &mut warnings);
    Ok((phases, d.backend.then(&solved_by)))
}

/// The calibration from detections already made (several solver settings can share one
/// detection pass), with the swarm on the chosen backend.
pub fn calibrate_detected_on(
    ds: &Dataset,
    config: &CalibrationConfig,
    detections: &Detections,
    backend: Backend<'_>,
    progress: &Progress<'_>,
) -> Result<Calibration> {
    let nop = || {};
    let mut frames = assign_identities(ds, &detections.frames, config.detector)?;
    let (mut phases, solved_by) =
        solve_phases_on(ds, &frames, config, backend, progress.phase.unwrap_or(&nop));
    let backend = detections.backend.then(&solved_by);
    let mut warnings = Vec::new();
    // The method pairs a frame of each curve per phase: with one sequence missing, every
    // phase rests on one curve's markers alone (weaker, and not the paper's method).
    for seq in 1..=2u8 {
        if !ds.frames.iter().any(|f| f.sequence == seq) {
            warnings.push(format!(
                "sequence {seq} (curve C{seq}) has no frames: every phase is solved from curve C{} alone",
                3 - seq
            ));
        }
    }
    let applied = estimate_and_apply(ds, &mut frames, &mut phases, config, &mut warnings);
    let shared = applied.as_ref().and_then(|a| {
        a.covariance
            .as_ref()
            .map(|c| (a.sensitivities.as_slice(), c))
    });
    let uncertainty = (config.detector == Detector::Markers).then(|| {
        crate::calibrate::uncertainty::uncertainty(
            ds,
            &frames,
            &phases,
            config.rotation,
            config.fitness,
            shared,
        )
    });
    if let Some(u) = &uncertainty {
        warnings.extend(u.warnings.iter().cloned());
    }
    // A number that is not finite is never reported as a result (a geometry the reader
    // let through but the chain cannot carry).
    for p in &phases {
        if let Some(s) = &p.solution {
            if !(s.fitness.is_finite() && s.params.iter().all(|x| x.is_finite())) {
                return Err(crate::Error::Invalid(format!(
                    "cycle {} phase {}: the calibration gave a non-finite rotation or fitness (check dataset.json's geometry and the poses)",
                    p.cycle, p.phase
                )));
            }
        }
    }
    let evaluation = evaluate_with_intervals(ds, &frames, &phases, config.rotation);
    let truth = evaluate_truth(ds, &frames, &phases, config.rotation, uncertainty.as_ref());
    Ok(Calibration {
        config: *config,
        frames,
        phases,
        evaluation,
        truth,
        backend,
        estimated: applied.map(|a| a.estimated),
        uncertainty,
        warnings,
    })
}
