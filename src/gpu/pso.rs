//! The swarm on the GPU (`shaders/pso.wgsl`): every phase in one dispatch, one
//! workgroup per phase, the iteration loop inside the shader.
//!
//! Parity contract with the CPU twin (`src/solve/pso.rs`), tested in
//! `tests/parity_pso.rs`: the same random numbers bit for bit (integer hash); the same
//! stop rule in at least 95% of phases (100% measured over 8 cycles; with the paper's
//! rotation and fitness 90–98%, reported, not required); after the f64 refinement, solutions within
//! 0.01° of the CPU's. (WGSL lets the compiler fuse multiply-adds, so f32 trajectories
//! may part after many iterations; the refinement removes the difference.) With the
//! paper's fitness, which is multimodal, parted trajectories can settle in different
//! minima: measured in 1 of 720 phases (0.27° apart, fitness 7 % higher on the GPU), so
//! there one phase in 90 may miss the 0.01° with its fitness within 10 %; with the full
//! fitness no phase of 1 440 did.

use bytemuck::{Pod, Zeroable};

use crate::error::{Error, Result};
use crate::geometry::RotationMode;
use crate::gpu::{GpuContext, Step};
use crate::solve::fitness::{RowMoments, SwarmProblem};
use crate::solve::pso::{StopRule, SwarmConfig, SwarmResult};

/// Workgroup size of `swarm` (shaders/pso.wgsl PSO_WORKGROUP): at most this many particles.
pub const PSO_WORKGROUP: usize = 64;
pub const SHADER: &str = include_str!("../../shaders/pso.wgsl");

/// WGSL twin: `Params`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuParams {
    pub seed: u32,
    pub particles: u32,
    pub mode: u32,
    pub max_iter: u32,
    pub target_fitness: f32,
    pub stall_iters: u32,
    pub stall_rel: f32,
    pub inertia: f32,
    pub c1: f32,
    pub c2: f32,
    pub vmax_fraction: f32,
    pub problems: u32,
}

/// WGSL twin: `Row`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuRow {
    pub s: [f32; 6],
    pub t: [f32; 3],
    pub c: f32,
    pub q: [f32; 3],
    pub bbar: f32,
    pub wsum: f32,
    pub pad: f32,
}

/// WGSL twin: `Problem`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuProblem {
    pub rows: [GpuRow; 3],
    pub phase_key: u32,
    pub pad: [u32; 3],
}

/// WGSL twin: `SwarmOut`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuResult {
    pub params: [f32; 4],
    pub fitness: f32,
    pub iterations: u32,
    pub stop: u32,
    pub pad: u32,
}

/// WGSL twin: `RngProbe`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GpuRngProbe {
    pub seed: u32,
    pub phase: u32,
    pub count: u32,
    pub pad: u32,
}

impl From<&RowMoments> for GpuRow {
    fn from(m: &RowMoments) -> Self {
        GpuRow {
            s: m.s,
            t: m.t,
            c: m.c,
            q: m.qbar,
            bbar: m.bbar,
            wsum: m.wsum,
            pad: 0.0,
        }
    }
}

/// The compiled swarm and probe pipelines.
#[derive(Debug)]
pub struct PsoKernel {
    swarm: wgpu::ComputePipeline,
    probe: wgpu::ComputePipeline,
}

impl PsoKernel {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let module = ctx.shader("pso.wgsl", SHADER)?;
        Ok(PsoKernel {
            swarm: ctx.pipeline(&module, "pso.wgsl", "swarm")?,
            probe: ctx.pipeline(&module, "pso.wgsl", "rng_probe")?,
        })
    }

    /// Runs the swarm on every `(phase_key, problem)` in one submission.
    pub fn run(
        &self,
        ctx: &GpuContext,
        mode: RotationMode,
        config: &SwarmConfig,
        seed: u32,
        problems: &[(u32, SwarmProblem)],
    ) -> Result<Vec<SwarmResult>> {
        if problems.is_empty() {
            return Ok(Vec::new());
        }
        if config.particles == 0 || config.particles > PSO_WORKGROUP {
            return Err(Error::Gpu(format!(
                "the GPU swarm runs 1 to {PSO_WORKGROUP} particles (asked {})",
                config.particles
            )));
        }
        let max_groups = ctx.limits.max_compute_workgroups_per_dimension as usize;
        if problems.len() > max_groups {
            return Err(Error::Gpu(format!(
                "{} phases exceed the adapter's {max_groups} workgroups per dispatch",
                problems.len()
            )));
        }
        let params = GpuParams {
            seed,
            particles: config.particles as u32,
            mode: match mode {
                RotationMode::Paper => 0,
                RotationMode::Unit => 1,
            },
            max_iter: config.max_iter,
            target_fitness: config.target,
            stall_iters: config.stall_iters,
            stall_rel: config.stall_rel,
            inertia: config.inertia,
            c1: config.c1,
            c2: config.c2,
            vmax_fraction: config.vmax_fraction,
            problems: problems.len() as u32,
        };
        let gpu_problems: Vec<GpuProblem> = problems
            .iter()
            .map(|(key, p)| GpuProblem {
                rows: [
                    (&p.rows[0]).into(),
                    (&p.rows[1]).into(),
                    (&p.rows[2]).into(),
                ],
                phase_key: *key,
                pad: [0; 3],
            })
            .collect();
        let ub = ctx.upload(
            "pso params",
            bytemuck::bytes_of(&params),
            wgpu::BufferUsages::UNIFORM,
        );
        let pb = ctx.upload(
            "pso problems",
            bytemuck::cast_slice(&gpu_problems),
            wgpu::BufferUsages::STORAGE,
        );
        let ob = ctx.scratch(
            "pso results",
            (problems.len() * std::mem::size_of::<GpuResult>()) as u64,
            true,
        );
        let groups = [problems.len() as u32, 1, 1];
        ctx.dispatch(
            "pso",
            &[Step {
                pipeline: &self.swarm,
                bindings: &[(0, &ub), (1, &pb), (2, &ob)],
                groups,
            }],
        );
        let out: Vec<GpuResult> = ctx.read("pso results", &ob, problems.len())?;
        out.iter()
            .map(|r| {
                let stop = match r.stop {
                    0 => StopRule::Target,
                    1 => StopRule::MaxIter,
                    2 => StopRule::Stagnation,
                    s => return Err(Error::Gpu(format!("pso.wgsl returned stop code {s}"))),
                };
                Ok(SwarmResult {
                    params: r.params,
                    fitness: r.fitness,
                    iterations: r.iterations,
                    stop,
                })
            })
            .collect()
    }

    /// The swarm's uniform draws as the shader computes them: entry `i` is particle
    /// `i % 64`, iteration `(i / 64) % 16`, dimension `i / 1024`.
    pub fn random_numbers(
        &self,
        ctx: &GpuContext,
        seed: u32,
        phase: u32,
        count: u32,
    ) -> Result<Vec<f32>> {
        let probe = GpuRngProbe {
            seed,
            phase,
            count,
            pad: 0,
        };
        let ub = ctx.upload(
            "rng probe",
            bytemuck::bytes_of(&probe),
            wgpu::BufferUsages::UNIFORM,
        );
        let ob = ctx.scratch("rng out", count as u64 * 4, true);
        let groups = [count.div_ceil(64), 1, 1];
        ctx.dispatch(
            "rng probe",
            &[Step {
                pipeline: &self.probe,
                bindings: &[(3, &ub), (4, &ob)],
                groups,
            }],
        );
        ctx.read("rng probe", &ob, count as usize)
    }
}
