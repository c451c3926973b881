//! The swarm on the GPU (`shaders/pso.wgsl`): every phase in one dispatch, one
//! workgroup per phase, the iteration loop inside the shader; one submission per call
//! (the copy of the results to the host-mapped buffer in the same encoder), on buffers
//! pooled in the kernel.
//!
//! Parity contract with the CPU twin (`src/solve/pso.rs`), tested in
//! `tests/parity_pso.rs`: the same random numbers bit for bit (integer hash); the same
//! stop rule in at least 95 % of phases (85 % with the paper's rotation and fitness,
//! whose flat valley lets rounding decide); each reported fitness that of the reported
//! parameters (within an ulp of the terms the f32 fitness cancels); after the f64
//! refinement, solutions within 1e-4° of the CPU's. (A compiler may fuse multiply-adds,
//! so f32 trajectories part after a rounding differs; the refinement removes the
//! difference.) With the paper's fitness, which is multimodal, parted trajectories can
//! settle in different minima: one phase in 90 may then miss the bar, each answer
//! plausible on its own; with the full fitness none may.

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

/// The swarm's buffers, kept for the next call: uniform, problems, results and the
/// host-mapped copy, for up to `capacity` phases.
#[derive(Debug)]
struct Pool {
    capacity: usize,
    params: wgpu::Buffer,
    problems: wgpu::Buffer,
    results: wgpu::Buffer,
    staging: wgpu::Buffer,
}

impl Pool {
    fn new(ctx: &GpuContext, capacity: usize) -> Self {
        let buffer = |label: &str, size: usize, usage: wgpu::BufferUsages| {
            ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: size as u64,
                usage,
                mapped_at_creation: false,
            })
        };
        use wgpu::BufferUsages as U;
        let results = capacity * std::mem::size_of::<GpuResult>();
        Pool {
            capacity,
            params: buffer(
                "pso params",
                std::mem::size_of::<GpuParams>(),
                U::UNIFORM | U::COPY_DST,
            ),
            problems: buffer(
                "pso problems",
                capacity * std::mem::size_of::<GpuProblem>(),
                U::STORAGE | U::COPY_DST,
            ),
            results: buffer("pso results", results, U::STORAGE | U::COPY_SRC),
            staging: buffer("pso readback", results, U::MAP_READ | U::COPY_DST),
        }
    }
}

/// The compiled swarm and probe pipelines, and the swarm's buffer pool.
#[derive(Debug)]
pub struct PsoKernel {
    swarm: wgpu::ComputePipeline,
    probe: wgpu::ComputePipeline,
    pool: std::sync::Mutex<Option<Pool>>,
    pools_built: std::sync::atomic::AtomicUsize,
}

impl PsoKernel {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let module = ctx.shader("pso.wgsl", SHADER)?;
        Ok(PsoKernel {
            swarm: ctx.pipeline(&module, "pso.wgsl", "swarm")?,
            probe: ctx.pipeline(&module, "pso.wgsl", "rng_probe")?,
            pool: std::sync::Mutex::new(None),
            pools_built: std::sync::atomic::AtomicUsize::new(0),
        })
    }

    /// How many times the buffer pool was (re)built: once for a steady run (it grows only
    /// when a call has more phases than any before).
    pub fn pools_built(&self) -> usize {
        self.pools_built.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Runs the swarm on every `(phase_key, problem)`: one submission (the dispatch and
    /// the copy of its results to the host-mapped buffer in one encoder), one wait, on
    /// pooled buffers.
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
        let mut guard = self
            .pool
            .lock()
            .map_err(|_| Error::Gpu("swarm buffer pool poisoned by an earlier panic".into()))?;
        if guard.as_ref().is_none_or(|p| p.capacity < problems.len()) {
            *guard = Some(Pool::new(ctx, problems.len()));
            self.pools_built
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        let Some(pool) = guard.as_ref() else {
            return Err(Error::Gpu("swarm buffer pool missing".into()));
        };
        ctx.queue
            .write_buffer(&pool.params, 0, bytemuck::bytes_of(&params));
        ctx.queue
            .write_buffer(&pool.problems, 0, bytemuck::cast_slice(&gpu_problems));
        let mut enc = ctx.encoder("pso");
        ctx.encode(
            &mut enc,
            "pso",
            &[Step {
                pipeline: &self.swarm,
                bindings: &[(0, &pool.params), (1, &pool.problems), (2, &pool.results)],
                groups: [problems.len() as u32, 1, 1],
            }],
        );
        let size = (problems.len() * std::mem::size_of::<GpuResult>()) as u64;
        let raw = ctx.submit_and_read(enc, &pool.results, &pool.staging, size)?;
        let out: &[GpuResult] =
            bytemuck::try_cast_slice(&raw).map_err(|e| Error::Gpu(format!("pso results: {e}")))?;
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
