//! Where a calibration's stages run: the CPU, or a GPU adapter with the kernels compiled
//! on it. A GPU error never loses work: the stage runs on the CPU instead and the
//! [`BackendUsed`] record (or the returned reason) says so.

use crate::calibrate::config::{detect_frame, CalibrationConfig, ORB_MERGE_PX};
use crate::detect::markers::{orb_markers, Detection, Detector, MarkerParams, PAPER_ORB_FEATURES};
use crate::error::Result;
use crate::gpu::markers::MarkerKernel;
use crate::gpu::orb::OrbKernel;
use crate::gpu::pso::PsoKernel;
use crate::gpu::GpuContext;
use crate::image::GrayView;
use crate::recording::DatasetMeta;
use crate::solve::{self, fitness::swarm_problem, MarkerObservation, PhaseSolution, SolverConfig};

/// The GPU kernels a calibration runs, compiled once.
#[derive(Debug)]
pub struct GpuKernels {
    pub swarm: PsoKernel,
    pub markers: MarkerKernel,
    pub orb: OrbKernel,
}

impl GpuKernels {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(GpuKernels {
            swarm: PsoKernel::new(ctx)?,
            markers: MarkerKernel::new(ctx)?,
            orb: OrbKernel::new(ctx)?,
        })
    }
}

/// Where detection and the swarm run.
#[derive(Debug, Clone, Copy)]
pub enum Backend<'a> {
    Cpu,
    /// Detection and the swarm on the GPU: offline in batches (a cycle's frames, all
    /// phases' swarms in one submission), live one frame / one phase at a time;
    /// identities, the chain and the refinement stay on the CPU (f64).
    Gpu {
        ctx: &'a GpuContext,
        kernels: &'a GpuKernels,
    },
}

/// Which backend actually ran each stage (a GPU failure falls back to the CPU).
#[derive(Debug, Clone, PartialEq)]
pub struct BackendUsed {
    /// "gpu" when any stage ran there, else "cpu".
    pub name: &'static str,
    pub adapter: Option<String>,
    /// Why (part of) the work was not done on the GPU although asked for.
    pub fallback: Option<String>,
    /// The stages that ran on the GPU: "markers", "swarm".
    pub stages: Vec<&'static str>,
}

impl BackendUsed {
    pub fn cpu() -> Self {
        BackendUsed {
            name: "cpu",
            adapter: None,
            fallback: None,
            stages: Vec::new(),
        }
    }

    /// Both stages' record in one.
    pub fn then(&self, next: &BackendUsed) -> BackendUsed {
        let stages: Vec<&'static str> = self.stages.iter().chain(&next.stages).copied().collect();
        let fallback: Vec<&str> = [&self.fallback, &next.fallback]
            .into_iter()
            .flatten()
            .map(String::as_str)
            .collect();
        BackendUsed {
            name: if stages.is_empty() { "cpu" } else { "gpu" },
            adapter: self.adapter.clone().or_else(|| next.adapter.clone()),
            fallback: (!fallback.is_empty()).then(|| fallback.join("; ")),
            stages,
        }
    }
}

/// An adapter and the calibration's kernels compiled on it, owned: what
/// [`Backend::Gpu`] borrows, for a caller that keeps them (the live engine, the CLI).
#[derive(Debug)]
pub struct GpuBackend {
    pub ctx: GpuContext,
    pub kernels: GpuKernels,
}

impl GpuBackend {
    pub fn new(ctx: GpuContext) -> Result<Self> {
        let kernels = GpuKernels::new(&ctx)?;
        Ok(GpuBackend { ctx, kernels })
    }

    pub fn backend(&self) -> Backend<'_> {
        Backend::Gpu {
            ctx: &self.ctx,
            kernels: &self.kernels,
        }
    }
}

impl<'a> From<Option<&'a GpuBackend>> for Backend<'a> {
    /// The GPU when there is one, else the CPU.
    fn from(gpu: Option<&'a GpuBackend>) -> Self {
        gpu.map_or(Backend::Cpu, GpuBackend::backend)
    }
}

/// [`detect_frame`] on the chosen backend, for a frame that arrives on its own (the live
/// engine): the pixels go to the GPU from where they lie (the ORB extraction copies them,
/// its pyramid owns level 0). A GPU error detects the frame on the CPU and returns why.
pub fn detect_frame_on(
    config: &CalibrationConfig,
    meta: &DatasetMeta,
    sequence: u8,
    img: GrayView<'_>,
    backend: Backend<'_>,
) -> (Vec<Detection>, Option<String>) {
    let Backend::Gpu { ctx, kernels } = backend else {
        return (detect_frame(config, meta, sequence, img), None);
    };
    let count = meta.markers(sequence).len();
    let found = match config.detector {
        Detector::Markers => {
            let p = MarkerParams::of(meta, count);
            kernels
                .markers
                .detect(ctx, &[img], &p)
                .map(|b| b.detections.into_iter().next().unwrap_or_default())
        }
        Detector::Orb => kernels
            .orb
            .detect_and_compute(ctx, &[&img.to_owned()], PAPER_ORB_FEATURES)
            .map(|b| {
                b.results
                    .first()
                    .map(|r| orb_markers(&r.keypoints, count, ORB_MERGE_PX))
                    .unwrap_or_default()
            }),
    };
    match found {
        Ok(d) => (d, None),
        Err(e) => (
            detect_frame(config, meta, sequence, img),
            Some(format!(
                "GPU {} detection failed ({e}); detected on the CPU instead",
                config.detector.name()
            )),
        ),
    }
}

/// [`solve::solve`] with the swarm on the chosen backend (the refinement and the restart
/// rule on the CPU, as for a batch). A GPU error solves the phase on the CPU and returns why.
pub fn solve_phase_on(
    solver: &SolverConfig,
    key: u32,
    obs: &[MarkerObservation],
    backend: Backend<'_>,
) -> (Option<PhaseSolution>, Option<String>) {
    let Backend::Gpu { ctx, kernels } = backend else {
        return (solve::solve(solver, key, obs), None);
    };
    if obs.is_empty() {
        return (None, None);
    }
    let problem = [(key, swarm_problem(obs, solver.fitness))];
    match kernels
        .swarm
        .run(ctx, solver.rotation, &solver.swarm, solver.seed, &problem)
    {
        Ok(r) if r.len() == 1 => (Some(finish_swarm(solver, key, obs, &r[0])), None),
        Ok(r) => (
            solve::solve(solver, key, obs),
            Some(format!(
                "the GPU swarm returned {} results for one phase; solved on the CPU instead",
                r.len()
            )),
        ),
        Err(e) => (
            solve::solve(solver, key, obs),
            Some(format!(
                "the GPU swarm failed ({e}); solved on the CPU instead"
            )),
        ),
    }
}

/// A GPU swarm's answer refined and checked as the CPU path does its own.
pub fn finish_swarm(
    solver: &SolverConfig,
    key: u32,
    obs: &[MarkerObservation],
    swarm: &solve::pso::SwarmResult,
) -> PhaseSolution {
    solve::refined(solver, key, obs, swarm)
}
