//! The calibration of a recording: markers in every frame → identities → per-phase
//! problems → swarm + refinement → CR/TRE under both protocols → errors against truth.
//! Uses the stages below it (recording, io, detect, solve, gpu); the live engine, the
//! reports and the command line use it.
//!
//! This file is the pipeline. Beside it: what every part shares ([`config`]: what a
//! calibration is asked to do; [`frames`]: a frame's markers and chain, a phase's result;
//! [`stats`]), where each stage runs ([`backend`]), which detection is which ball
//! ([`identity`]), CR/TRE ([`eval`]), how sure each phase is ([`uncertainty`]), and what
//! the rig gets wrong, estimated from the recording itself ([`estimate`]).

use nalgebra::Matrix4;

pub mod backend;
pub mod breathing;
pub mod config;
pub mod estimate;
pub mod eval;
pub mod frames;
pub mod identity;
pub mod stats;
pub mod uncertainty;
pub mod verdict;

pub use backend::{Backend, BackendUsed, GpuBackend, GpuKernels};
pub use config::{detect_frame, CalibrationConfig, ORB_MERGE_PX, RECALL_GATE_PX, TRACK_GATE_PX};
pub use estimate::apply::{estimate_and_apply, Applied};
pub use eval::{
    evaluate, evaluate_truth, evaluate_with_intervals, truth_rotation, Evaluation, MarkerRow,
    TruthEvaluation,
};
pub use frames::{
    frame_chain, frames_with_markers, observations, phase_observations, FrameMarkers, PhaseResult,
};
pub use identity::{assign_frame, assign_identities, select_curve, SPACING_TOLERANCE_MM};

use crate::detect::markers::{orb_markers, Detection, Detector, MarkerParams, PAPER_ORB_FEATURES};
use crate::error::Result;
use crate::geometry::{bracket_to_breast, breast_rotation};
use crate::io::dataset::load_frame;
use crate::recording::Dataset;
use crate::solve::{self, MarkerObservation};
use crate::stopwatch;
use estimate::Estimated;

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
    pub uncertainty: Option<uncertainty::Uncertainty>,
    /// Findings about this calibration (dataset warnings are in the dataset).
    pub warnings: Vec<String>,
    /// Whether it is usable (judged from the recording and the result, never a truth).
    pub verdict: verdict::Verdict,
    /// Every breath of both curves and every frame's phase.
    pub phasing: breathing::Phasing,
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

/// The phases of `phasing`, unsolved, sorted by (breath, phase).
fn group_phases(phasing: &breathing::Phasing) -> Vec<PhaseResult> {
    phasing
        .groups
        .iter()
        .map(|&(cycle, phase, frames)| PhaseResult {
            cycle,
            phase,
            frames,
            solution: None,
        })
        .collect()
}

/// Phases the frames by the dataset's `breathing.phase` ([`breathing::phasing`]) and
/// solves every phase on the CPU (on all cores).
pub fn solve_phases(
    ds: &Dataset,
    frames: &[FrameMarkers],
    config: &CalibrationConfig,
    progress: &(dyn Fn() + Sync),
) -> Vec<PhaseResult> {
    solve_phased(
        ds,
        frames,
        &breathing::phasing(ds, frames),
        config,
        progress,
    )
}

/// Solves every phase of `phasing` on the CPU (on all cores).
pub fn solve_phased(
    ds: &Dataset,
    frames: &[FrameMarkers],
    phasing: &breathing::Phasing,
    config: &CalibrationConfig,
    progress: &(dyn Fn() + Sync),
) -> Vec<PhaseResult> {
    let fpc = ds.meta.frames_per_cycle;
    let mut phases = group_phases(phasing);
    let solver = config.solver();
    let obs = chain(ds, frames, &phases);
    let keyed: Vec<(u32, &[MarkerObservation])> = phases
        .iter()
        .zip(&obs)
        .map(|(p, o)| (p.cycle * fpc + p.phase, o.as_slice()))
        .collect();
    // Progress is counted by the swarm, the long half (the refinement is a closed form
    // or a few steps).
    let swarms = stopwatch::stage("swarm", || {
        crate::par::map(&keyed, |&(key, o)| {
            let s = (!o.is_empty()).then(|| solve::swarm(&solver, key, o));
            progress();
            s
        })
    });
    let solutions = stopwatch::stage("refinement", || {
        crate::par::map(
            &keyed.iter().zip(&swarms).collect::<Vec<_>>(),
            |&(&(key, o), sw)| sw.as_ref().map(|sw| solve::refined(&solver, key, o, sw)),
        )
    });
    for (p, s) in phases.iter_mut().zip(solutions) {
        p.solution = s;
    }
    phases
}

/// Every phase's markers carried through the chain into the breast frame (the solver's
/// observations), on all cores.
fn chain(
    ds: &Dataset,
    frames: &[FrameMarkers],
    phases: &[PhaseResult],
) -> Vec<Vec<MarkerObservation>> {
    stopwatch::stage("chain", || {
        crate::par::map(phases, |p| observations(ds, frames, p.frames))
    })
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
    let phasing = breathing::phasing(ds, frames);
    solve_phased_on(ds, frames, &phasing, config, backend, progress)
}

/// [`solve_phased`] with the swarm on the chosen backend.
pub fn solve_phased_on(
    ds: &Dataset,
    frames: &[FrameMarkers],
    phasing: &breathing::Phasing,
    config: &CalibrationConfig,
    backend: Backend<'_>,
    progress: &(dyn Fn() + Sync),
) -> (Vec<PhaseResult>, BackendUsed) {
    let Backend::Gpu { ctx, kernels } = backend else {
        return (
            solve_phased(ds, frames, phasing, config, progress),
            BackendUsed::cpu(),
        );
    };
    let fpc = ds.meta.frames_per_cycle;
    let mut phases = group_phases(phasing);
    let solver = config.solver();
    let obs = chain(ds, frames, &phases);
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
    match stopwatch::stage("swarm", || {
        kernels
            .swarm
            .run(ctx, config.rotation, &config.swarm, solver.seed, &problems)
    }) {
        Ok(results) => {
            let done = stopwatch::stage("refinement", || {
                crate::par::map(
                    &work.iter().zip(&results).collect::<Vec<_>>(),
                    |&(&i, r)| {
                        let key = phases[i].cycle * fpc + phases[i].phase;
                        let s = backend::finish_swarm(&solver, key, &obs[i], r);
                        progress();
                        s
                    },
                )
            });
            for (&i, s) in work.iter().zip(done) {
                phases[i].solution = Some(s);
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
            (solve_phased(ds, frames, phasing, config, progress), used)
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
    let detections = stopwatch::stage("markers", || {
        detect_frames_on(ds, config, backend, progress.frame.unwrap_or(&nop))
    })?;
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
    let d = stopwatch::stage("markers", || detect_frames_on(ds, config, backend, &nop))?;
    let mut frames = stopwatch::stage("identities", || {
        assign_identities(ds, &d.frames, config.detector)
    })?;
    let phasing = stopwatch::stage("phasing", || breathing::phasing(ds, &frames));
    let (mut phases, solved_by) = solve_phased_on(ds, &frames, &phasing, config, backend, &nop);
    let mut warnings = Vec::new();
    stopwatch::stage("estimation", || {
        estimate_and_apply(ds, &mut frames, &mut phases, config, &mut warnings)
    });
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
    let mut frames = stopwatch::stage("identities", || {
        assign_identities(ds, &detections.frames, config.detector)
    })?;
    let phasing = stopwatch::stage("phasing", || breathing::phasing(ds, &frames));
    if phasing.groups.is_empty() && !frames.is_empty() {
        return Err(crate::error::Error::Invalid(format!(
            "breathing.phase {:?}: no whole breath was found in either curve, so no frame has a phase ({})",
            phasing.rule,
            phasing.warnings.join("; ")
        )));
    }
    let (mut phases, solved_by) = solve_phased_on(
        ds,
        &frames,
        &phasing,
        config,
        backend,
        progress.phase.unwrap_or(&nop),
    );
    let backend = detections.backend.then(&solved_by);
    let mut warnings = phasing.warnings.clone();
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
    let applied = stopwatch::stage("estimation", || {
        estimate_and_apply(ds, &mut frames, &mut phases, config, &mut warnings)
    });
    let shared = applied.as_ref().map(|a| uncertainty::Shared {
        linear: a
            .covariance
            .as_ref()
            .map(|c| (a.sensitivities.as_slice(), c)),
        lag_spread: &a.lag_spread,
    });
    let uncertainty = (config.detector == Detector::Markers).then(|| {
        stopwatch::stage("uncertainty", || {
            uncertainty::uncertainty(
                ds,
                &frames,
                &phases,
                config.rotation,
                config.fitness,
                shared,
            )
        })
    });
    if let Some(u) = &uncertainty {
        warnings.extend(u.warnings.iter().cloned());
    }
    // A number that is not finite is never reported as a result (a geometry the reader
    // let through but the chain cannot carry).
    for p in &phases {
        if let Some(s) = &p.solution {
            if !(s.fitness.is_finite() && s.params.iter().all(|x| x.is_finite())) {
                return Err(crate::error::Error::Invalid(format!(
                    "cycle {} phase {}: the calibration gave a non-finite rotation or fitness (check dataset.json's geometry and the poses)",
                    p.cycle, p.phase
                )));
            }
        }
    }
    let evaluation = stopwatch::stage("evaluation", || {
        evaluate_with_intervals(ds, &frames, &phases, config.rotation)
    });
    let truth = stopwatch::stage("truth", || {
        evaluate_truth(ds, &frames, &phases, config.rotation, uncertainty.as_ref())
    });
    let mut cal = Calibration {
        config: *config,
        frames,
        phases,
        evaluation,
        truth,
        backend,
        estimated: applied.map(|a| a.estimated),
        uncertainty,
        warnings,
        verdict: verdict::Verdict::unjudged(),
        phasing,
    };
    cal.verdict = stopwatch::stage("verdict", || {
        verdict::verdict(ds, &cal, Some(&detections.frames))
    });
    Ok(cal)
}
