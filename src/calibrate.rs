//! The whole calibration on the CPU: markers in every frame → per-phase problems →
//! swarm + refinement → CR/TRE under both protocols → errors against truth.

use nalgebra::{Matrix4, Vector3};

pub use crate::backend::{Backend, BackendUsed, GpuBackend, GpuKernels};
use crate::dataset::Dataset;
use crate::detect::markers::{
    detect_markers, orb_markers, paper_orb_markers, Detection, Detector, MarkerParams,
    PAPER_ORB_FEATURES,
};
use crate::error::Result;
use crate::estimate::{EstimateMode, Estimated, FrameInput, PhaseInput, Problem};
pub use crate::eval::{
    evaluate, evaluate_truth, evaluate_with_intervals, Evaluation, MarkerRow, TruthEvaluation,
};
use crate::geometry::{
    bracket_point, bracket_to_breast, breast_rotation, image_to_bracket, RotationMode,
};
use crate::io::dataset::load_frame;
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
    meta: &crate::dataset::DatasetMeta,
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

/// Assigns marker identities: among a frame's candidates the full set of a curve's
/// markers is the subset whose spacings match the curve's ([`select_curve`]), ordered
/// along the curve (the candidates' bracket-frame points projected on the direction from
/// marker 1 to the last marker); a frame without such a subset follows the previous
/// frame's identified markers within [`TRACK_GATE_PX`]. Nothing is invented: unmatched
/// markers stay `None`.
pub fn assign_identities(
    ds: &Dataset,
    detections: &[Vec<Detection>],
    detector: Detector,
) -> Result<Vec<FrameMarkers>> {
    let mut out: Vec<FrameMarkers> = Vec::with_capacity(ds.frames.len());
    for (i, dets) in detections.iter().enumerate() {
        let mut fm = frame_geometry(ds, i)?;
        let prev = out.last();
        assign_frame(&ds.meta, &mut fm, dets, prev, detector);
        out.push(fm);
    }
    Ok(out)
}

/// A subset of candidates is a curve's full set of markers when every one of its
/// pairwise distances differs from the curve's known one by at most this (mm). A rigid
/// chain keeps distances within the image plane, and an axial offset common to every
/// ball does not change them; a speckle blob or another structure in a ball's place
/// misses by millimetres. (Every pair, not their RMS: a false end marker swung about its
/// neighbour keeps that spacing and moves the others by about a millimetre each, which
/// an RMS over six pairs dilutes below one.)
pub const SPACING_TOLERANCE_MM: f64 = 1.0;

/// The curve's markers among `dets` (strongest first): a subset of as many candidates
/// as the curve has markers whose pairwise distances in the image plane (mm) match the
/// known ones within [`SPACING_TOLERANCE_MM`] (each pair), ordered along the curve; `None`
/// when there is none. The rig's markers are equally spaced along a line, so a set
/// shifted by one spacing (a false candidate beyond one end, a ball missed at the other)
/// fits as well as the true one: among the fitting subsets the one that keeps the
/// previous frame's identities (`prev`: each marker within [`TRACK_GATE_PX`] of where it
/// was, the closest in sum) wins; without a usable previous frame, the one of the
/// strongest candidates (summed score), then the best spacing.
pub fn select_curve(
    meta: &crate::dataset::DatasetMeta,
    fm: &FrameMarkers,
    dets: &[Detection],
    prev: Option<&FrameMarkers>,
) -> Option<Vec<[f64; 2]>> {
    let g = &meta.image;
    let truth = meta.markers(fm.sequence);
    let n = truth.len();
    if n == 0 || dets.len() < n {
        return None;
    }
    let known: Vec<f64> = (0..n)
        .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
        .map(|(i, j)| (Vector3::from(truth[i]) - Vector3::from(truth[j])).norm())
        .collect();
    let dir = Vector3::from(truth[n - 1]) - Vector3::from(truth[0]);
    let along: Vec<f64> = dets
        .iter()
        .map(|d| bracket_point(&fm.image_to_bracket, g, d.u, d.v).dot(&dir))
        .collect();
    let [ku, kv] = g.mm_per_px;
    let mm = |a: &Detection, b: &Detection| ((a.u - b.u) * ku).hypot((a.v - b.v) * kv);
    // The previous frame's full set of identities, if there is one.
    let before: Option<Vec<[f64; 2]>> = prev
        .filter(|p| p.markers.len() == n)
        .and_then(|p| p.markers.iter().copied().collect());
    // (tracking distance if any, −summed score, spacing RMS, order): lowest wins.
    let mut best: Option<((f64, f64, f64), Vec<usize>)> = None;
    let mut pick: Vec<usize> = (0..n).collect();
    loop {
        let mut order = pick.clone();
        order.sort_by(|&a, &b| along[a].total_cmp(&along[b]));
        let mut k = 0;
        let (mut sq, mut worst) = (0.0, 0.0f64);
        for i in 0..n {
            for j in i + 1..n {
                let e = mm(&dets[order[i]], &dets[order[j]]) - known[k];
                sq += e * e;
                worst = worst.max(e.abs());
                k += 1;
            }
        }
        let rms = if k > 0 { (sq / k as f64).sqrt() } else { 0.0 };
        if worst <= SPACING_TOLERANCE_MM {
            let track = before.as_ref().map(|b| {
                let d: Vec<f64> = order
                    .iter()
                    .zip(b)
                    .map(|(&i, p)| (dets[i].u - p[0]).hypot(dets[i].v - p[1]))
                    .collect();
                if d.iter().all(|&x| x <= TRACK_GATE_PX) {
                    d.iter().sum::<f64>()
                } else {
                    f64::INFINITY
                }
            });
            let score: f64 = order.iter().map(|&i| dets[i].score).sum();
            let key = (track.unwrap_or(0.0), -score, rms);
            let better = best.as_ref().is_none_or(|(b, _)| {
                key.0
                    .total_cmp(&b.0)
                    .then(key.1.total_cmp(&b.1))
                    .then(key.2.total_cmp(&b.2))
                    .is_lt()
            });
            if better {
                best = Some((key, order));
            }
        }
        // The next n-subset in lexicographic order.
        let m = dets.len();
        let Some(i) = (0..n).rev().find(|&i| pick[i] < m - n + i) else {
            break;
        };
        pick[i] += 1;
        for j in i + 1..n {
            pick[j] = pick[j - 1] + 1;
        }
    }
    let (_, order) = best?;
    Some(order.iter().map(|&i| [dets[i].u, dets[i].v]).collect())
}

/// Detections ordered along the curve (their bracket-frame points projected on the
/// direction from marker 1 to the last marker).
fn order_along_curve(
    meta: &crate::dataset::DatasetMeta,
    fm: &FrameMarkers,
    dets: &[Detection],
) -> Vec<[f64; 2]> {
    let truth = meta.markers(fm.sequence);
    let dir = Vector3::from(truth[truth.len() - 1]) - Vector3::from(truth[0]);
    let mut order: Vec<(f64, [f64; 2])> = dets
        .iter()
        .map(|d| {
            (
                bracket_point(&fm.image_to_bracket, &meta.image, d.u, d.v).dot(&dir),
                [d.u, d.v],
            )
        })
        .collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0));
    order.into_iter().map(|(_, p)| p).collect()
}

/// [`assign_identities`] for one frame: `prev` is the frame processed before it (used
/// only when it is the same sequence's previous frame). The paper's ORB extraction
/// ([`Detector::Orb`]) is kept as printed: a frame with exactly as many highlights as
/// markers is ordered along the curve without the spacing check.
pub fn assign_frame(
    meta: &crate::dataset::DatasetMeta,
    fm: &mut FrameMarkers,
    dets: &[Detection],
    prev: Option<&FrameMarkers>,
    detector: Detector,
) {
    let prev = prev.filter(|p| p.sequence == fm.sequence && p.frame + 1 == fm.frame);
    let n = meta.markers(fm.sequence).len();
    let set = match detector {
        Detector::Markers => select_curve(meta, fm, dets, prev),
        Detector::Orb if dets.len() == n && n > 0 => Some(order_along_curve(meta, fm, dets)),
        Detector::Orb => None,
    };
    if let Some(set) = set {
        for (k, p) in set.into_iter().enumerate() {
            fm.markers[k] = Some(p);
        }
    } else if let Some(prev) = prev {
        // Greedy nearest pairs, closest first.
        let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
        for (di, d) in dets.iter().enumerate() {
            for (mi, m) in prev.markers.iter().enumerate() {
                if let Some(m) = m {
                    let dist = ((d.u - m[0]).powi(2) + (d.v - m[1]).powi(2)).sqrt();
                    if dist <= TRACK_GATE_PX {
                        pairs.push((dist, di, mi));
                    }
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut used = vec![false; dets.len()];
        for (_, di, mi) in pairs {
            if !used[di] && fm.markers.get(mi).is_some_and(|m| m.is_none()) {
                used[di] = true;
                fm.markers[mi] = Some([dets[di].u, dets[di].v]);
            }
        }
    }
    fm.detected = dets.len();
}

/// A frame's chain from its pose, no markers yet.
pub fn frame_chain(
    meta: &crate::dataset::DatasetMeta,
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
fn frame_geometry(ds: &Dataset, i: usize) -> Result<FrameMarkers> {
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
    pub uncertainty: Option<crate::uncertainty::Uncertainty>,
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
    meta: &crate::dataset::DatasetMeta,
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
                phases[i].solution = Some(crate::backend::finish_swarm(&solver, key, &obs[i], r));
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

/// Estimates the shared parameters `config.estimate` asks for ([`crate::estimate`]) and
/// applies what the data identify: every frame's markers move by the axial offset, its
/// chain takes the pose at the lag-shifted time (a frame without a tracker pose there
/// loses its markers, and `warnings` says so), and every solved phase is refined again
/// from the joint fit's rotation. `None` when nothing was asked.
pub fn estimate_and_apply(
    ds: &Dataset,
    frames: &mut [FrameMarkers],
    phases: &mut [PhaseResult],
    config: &CalibrationConfig,
    warnings: &mut Vec<String>,
) -> Option<Applied> {
    if config.estimate == EstimateMode::None || config.detector == Detector::Orb {
        return None;
    }
    let inputs: Vec<FrameInput> = frames
        .iter()
        .enumerate()
        .map(|(i, fm)| FrameInput {
            sequence: fm.sequence,
            timestamp_s: ds.frames.get(i).map_or(f64::NAN, |f| f.timestamp_s),
            markers: fm.markers.clone(),
        })
        .collect();
    let solved: Vec<usize> = (0..phases.len())
        .filter(|&i| phases[i].solution.is_some())
        .collect();
    let problem = Problem::new(
        &ds.meta,
        &ds.poses,
        &inputs,
        solved
            .iter()
            .map(|&i| PhaseInput {
                frames: phases[i].frames,
                params: phases[i]
                    .solution
                    .as_ref()
                    .map(|s| s.params.clone())
                    .unwrap_or_default(),
            })
            .collect(),
        config.rotation,
        config.fitness,
    );
    let (est, fit) = crate::estimate::estimate(&problem, config.estimate);
    let s = est.applied();
    let (mask, covariance) = crate::estimate::error_covariance(&est, &fit);
    // How each phase moves with the shared parameters, for its uncertainty.
    let n_phases = phases.len();
    let spread = |problem: &Problem<'_>| {
        let sens = crate::estimate::sensitivities(problem, s, mask);
        let mut out = vec![None; n_phases];
        for (k, &i) in solved.iter().enumerate() {
            out[i] = sens[k].clone();
        }
        out
    };
    if s == [0.0, 0.0] {
        return Some(Applied {
            sensitivities: spread(&problem),
            estimated: est,
            covariance,
        });
    }
    let dv = s[0] / ds.meta.image.mm_per_px[1];
    // The lag on the nanosecond grid every timestamp is on; a frame whose shifted time
    // falls past the tracker's first or last sample by no more than the lag's own
    // uncertainty takes that sample.
    let lag = crate::dataset::whole_ns(s[1]);
    let slack = est.lag_s.half_width.unwrap_or(0.0).max(1e-9);
    let mut lost = Vec::new();
    for (fm, f) in frames.iter_mut().zip(&ds.frames) {
        let t = crate::dataset::whole_ns(f.timestamp_s - lag);
        let samples = &ds.poses[fm.sequence as usize - 1];
        let clamped = match (samples.first(), samples.last()) {
            (Some(a), _) if t < a.timestamp_s && a.timestamp_s - t <= slack => a.timestamp_s,
            (_, Some(b)) if t > b.timestamp_s && t - b.timestamp_s <= slack => b.timestamp_s,
            _ => t,
        };
        match ds.pose_at(fm.sequence, clamped) {
            Ok(pose) => {
                fm.image_to_bracket =
                    image_to_bracket(&ds.meta.image, &pose, ds.meta.bracket_origin_in_tracker_mm);
                for m in fm.markers.iter_mut().flatten() {
                    m[1] += dv;
                }
            }
            Err(_) => {
                lost.push(format!("s{} f{}", fm.sequence, fm.frame));
                fm.markers.iter_mut().for_each(|m| *m = None);
            }
        }
    }
    if !lost.is_empty() {
        warnings.push(format!(
            "{} frames have no tracker pose at their lag-shifted time and are left out: {}{}",
            lost.len(),
            lost.iter().take(8).cloned().collect::<Vec<_>>().join(", "),
            if lost.len() > 8 { ", …" } else { "" }
        ));
    }
    let solver = config.solver();
    let polished = crate::par::map(&solved, |&i| {
        let obs = observations(ds, frames, phases[i].frames);
        let k = solved.iter().position(|&j| j == i);
        let start = k
            .and_then(|k| fit.params[k].clone())
            .or_else(|| phases[i].solution.as_ref().map(|s| s.params.clone()));
        match (start, &phases[i].solution) {
            (Some(start), Some(old)) if !obs.is_empty() => {
                Some(solve::repolish(&solver, old, &start, &obs))
            }
            _ => None,
        }
    });
    for (&i, sol) in solved.iter().zip(polished) {
        phases[i].solution = sol;
    }
    // The residual RMS of the calibration as applied (the fit's own iterate absorbs each
    // frame's drift; this one does not).
    let (mut sq, mut n) = (0.0, 0usize);
    let solver_mask = config.fitness;
    for &i in &solved {
        if let Some(sol) = &phases[i].solution {
            sq += sol.fitness;
            n += observations(ds, frames, phases[i].frames)
                .iter()
                .map(|o| o.mask(solver_mask).iter().filter(|k| **k).count())
                .sum::<usize>();
        }
    }
    let mut est = est;
    est.rms_after_mm = (sq / n.max(1) as f64).sqrt();
    let mut problem = problem;
    for (k, &i) in solved.iter().enumerate() {
        if let Some(sol) = &phases[i].solution {
            problem.phases[k].params = sol.params.clone();
        }
    }
    Some(Applied {
        sensitivities: spread(&problem),
        estimated: est,
        covariance,
    })
}

/// What [`estimate_and_apply`] estimated and applied.
#[derive(Debug, Clone)]
pub struct Applied {
    pub estimated: Estimated,
    /// Per phase, `∂θ/∂s` at the applied values for the parameters
    /// [`crate::estimate::error_covariance`] covers (offset first).
    pub sensitivities: Vec<Option<nalgebra::DMatrix<f64>>>,
    /// Their error covariance about the applied values (`None`: nothing estimated).
    pub covariance: Option<nalgebra::DMatrix<f64>>,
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
        crate::uncertainty::uncertainty(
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
