//! `sonocal bench`: the CPU and GPU paths on the same fixture (one simulated breathing
//! cycle, 2 × 90 frames held in memory), each stage timed as the median of repeated runs
//! after a warm-up, in one table. The per-kernel criterion benches are in `benches/`.

use std::time::Instant;

use serde::Serialize;

use crate::calibrate::estimate::EstimateMode;
use crate::calibrate::{
    assign_identities, detect_frames_on, observations, recalibrate, solve_phases_on, Backend,
    CalibrationConfig, GpuKernels,
};
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::io::dataset::load_frame;
use crate::recording::Dataset;
use crate::rng::fold_seed;
use crate::sim::{simulate, Fidelity, SimConfig};
use crate::solve::{fitness, pso};

#[path = "bench_stages.rs"]
mod stages;
use stages::stage_times;
pub use stages::StageTime;

/// One row of the table.
#[derive(Debug, Clone, Serialize)]
pub struct BenchRow {
    pub stage: &'static str,
    pub backend: &'static str,
    pub adapter: String,
    /// What one run of the stage does.
    pub work: String,
    /// Median wall time of one run, ms.
    pub ms_per_run: f64,
    /// A cycle's 180 frames over the run time.
    pub ms_per_frame: Option<f64>,
    /// The run time scaled to one cycle (180 frames, 90 phases).
    pub ms_per_cycle: Option<f64>,
    pub frames_per_s: Option<f64>,
    /// GPU time ÷ CPU time for the same stage (< 1: the GPU is faster).
    pub gpu_over_cpu: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub format: &'static str,
    pub machine: Machine,
    pub seed: u64,
    pub repeat: usize,
    pub frames_per_cycle: usize,
    pub rows: Vec<BenchRow>,
    /// One whole calibration (offset and lag estimated, uncertainty, CR/TRE) on the CPU,
    /// stage by stage ([`crate::stopwatch`]): each stage's median over the runs.
    pub stages: Vec<StageTime>,
    /// The machine's floor under the stages that read the frames: copying the cycle's
    /// frames' bytes once, one core, ms.
    pub floor_frames_copy_ms: f64,
    /// iceoryx2 alone: a 640×480 frame from `send` to the subscriber holding it.
    pub transport: Option<Transport>,
    /// The OpenIGTLink bridge (`igtl-acquire`) on 640×480 IMAGE messages.
    pub igtl: Option<IgtlBench>,
}

#[derive(Debug, Clone, Serialize)]
pub struct IgtlBench {
    /// One IMAGE decoded from memory into a shared-memory sample and published, ms
    /// (median and slowest of five runs' means).
    pub decode_ms_median: f64,
    pub decode_ms_max: f64,
    /// Unpaced over localhost TCP.
    pub frames: usize,
    pub frames_per_s: f64,
    pub frames_lost: u64,
    /// Paced at `rate_hz`: server write → subscriber holds the sample.
    pub rate_hz: f64,
    pub latency: Latency,
    /// `serve --igtl-listen`: what publishing a phase costs the engine with no client, a
    /// reading one, and a reading one beside one that stopped reading — paced, then
    /// unpaced until the stalled one is dropped.
    pub result_server: Vec<ResultServerRow>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ResultServerRow {
    pub clients: &'static str,
    pub calls: usize,
    #[serde(flatten)]
    pub cost: Latency,
    /// Clients dropped as slow during the run.
    pub dropped_slow: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Transport {
    pub samples: usize,
    pub rate_hz: f64,
    /// iceoryx2, send → the subscriber holds the sample (`p50_us`, `p99_us`, `max_us`).
    #[serde(flatten)]
    pub latency: Latency,
    /// The machine's floor under it: waking a sleeping thread through a futex
    /// (park/unpark) and through a unix datagram socket, no iceoryx2.
    pub floor_futex: Latency,
    pub floor_unix_datagram: Latency,
}

/// Percentiles of a latency sample, µs.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Latency {
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

impl Latency {
    /// Of sorted latencies in ns.
    fn of(sorted_ns: &[u64]) -> Self {
        let q = |f: f64| {
            sorted_ns
                .get(((sorted_ns.len() as f64 - 1.0) * f).round() as usize)
                .map_or(f64::NAN, |&v| v as f64 / 1e3)
        };
        Latency {
            p50_us: q(0.5),
            p99_us: q(0.99),
            max_us: q(1.0),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    pub cpu: String,
    pub cores: usize,
    pub gpu_adapter: Option<String>,
    /// True when the adapter is a CPU renderer (lavapipe): its times are a CPU's.
    pub gpu_is_software: bool,
}

/// What to run.
#[derive(Debug, Clone, Copy)]
pub struct BenchConfig {
    pub seed: u64,
    /// Timed runs per stage (after one warm-up); the median is reported.
    pub repeat: usize,
    /// Frames the ORB rows run on (all in one batch on the GPU).
    pub orb_frames: usize,
    /// Frames of the transport measurement (0: skip it).
    pub transport_samples: usize,
}

impl Default for BenchConfig {
    fn default() -> Self {
        BenchConfig {
            seed: 1,
            repeat: 5,
            orb_frames: 180,
            transport_samples: 1000,
        }
    }
}

/// The GPU side of a bench run.
#[derive(Debug, Clone, Copy)]
pub struct BenchGpu<'a> {
    pub ctx: &'a GpuContext,
    pub kernels: &'a GpuKernels,
}

/// Median wall time of `repeat` runs after one warm-up, in ms.
/// A scratch folder of the bench's, removed however the bench ends.
struct ReadFolder(std::path::PathBuf);

impl Drop for ReadFolder {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn time_ms(repeat: usize, mut run: impl FnMut() -> Result<()>) -> Result<f64> {
    run()?;
    let mut t: Vec<f64> = Vec::with_capacity(repeat.max(1));
    for _ in 0..repeat.max(1) {
        let start = Instant::now();
        run()?;
        t.push(start.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|v| v.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

/// The fixture: one realistic simulated cycle, frames in memory.
pub fn fixture(seed: u64) -> Dataset {
    simulate(&SimConfig::new(Fidelity::Realistic, 1, seed), &|| {})
}

fn gpu_only(stage: &str, backend: &crate::calibrate::BackendUsed, want: &[&str]) -> Result<()> {
    if want.iter().all(|w| backend.stages.contains(w)) {
        return Ok(());
    }
    Err(Error::Gpu(format!(
        "bench {stage}: the GPU did not run it ({}); refusing to time the CPU fallback as GPU",
        backend.fallback.as_deref().unwrap_or("no reason given")
    )))
}

/// Runs every stage on the CPU and, when given, on the GPU. `progress` gets each stage's
/// name as it starts.
pub fn run(
    cfg: &BenchConfig,
    gpu: Option<BenchGpu<'_>>,
    progress: &dyn Fn(&str),
) -> Result<BenchReport> {
    let ds = fixture(cfg.seed);
    let frames = ds.frames.len();
    let config = CalibrationConfig {
        seed: cfg.seed,
        ..CalibrationConfig::default()
    };
    let nop = || {};
    let cycle_frames = 2 * ds.meta.frames_per_cycle as usize;
    let per_cycle = cycle_frames as f64 / frames as f64;
    let adapter = gpu.map(|g| g.ctx.describe());
    let mut rows: Vec<BenchRow> = Vec::new();
    let mut push =
        |stage: &'static str, backend: &'static str, work: String, ms: f64, scale: Option<f64>| {
            let cpu_ms = rows
                .iter()
                .find(|r| r.stage == stage && r.backend == "cpu")
                .map(|r| r.ms_per_run);
            let cycle = scale.map(|s| ms * s);
            rows.push(BenchRow {
                stage,
                backend,
                adapter: if backend == "gpu" {
                    adapter.clone().unwrap_or_default()
                } else {
                    format!(
                        "{} ({} cores)",
                        cpu_name(),
                        std::thread::available_parallelism()
                            .map(|n| n.get())
                            .unwrap_or(1)
                    )
                },
                work,
                ms_per_run: ms,
                ms_per_frame: cycle.map(|c| c / cycle_frames as f64),
                ms_per_cycle: cycle,
                frames_per_s: cycle.map(|c| cycle_frames as f64 / (c / 1e3)),
                gpu_over_cpu: (backend == "gpu")
                    .then_some(cpu_ms.map(|c| ms / c))
                    .flatten(),
            });
        };

    // Markers: detection of every frame.
    progress("markers");
    let work = format!("{frames} frames 640×480, bright-sphere markers");
    let ms = time_ms(cfg.repeat, || {
        detect_frames_on(&ds, &config, Backend::Cpu, &nop).map(|_| ())
    })?;
    push("markers", "cpu", work.clone(), ms, Some(per_cycle));
    if let Some(g) = gpu {
        let backend = Backend::Gpu {
            ctx: g.ctx,
            kernels: g.kernels,
        };
        let ms = time_ms(cfg.repeat, || {
            let d = detect_frames_on(&ds, &config, backend, &nop)?;
            gpu_only("markers", &d.backend, &["markers"])
        })?;
        push("markers", "gpu", work, ms, Some(per_cycle));
    }

    // The swarm alone, every phase.
    progress("swarm");
    let detected = detect_frames_on(&ds, &config, Backend::Cpu, &nop)?;
    let fm = assign_identities(&ds, &detected.frames, config.detector)?;
    let (phases, _) = solve_phases_on(&ds, &fm, &config, Backend::Cpu, &nop);
    let problems: Vec<(u32, fitness::SwarmProblem)> = phases
        .iter()
        .map(|p| {
            (
                p.cycle * ds.meta.frames_per_cycle + p.phase,
                fitness::swarm_problem(&observations(&ds, &fm, p.frames), config.fitness),
            )
        })
        .collect();
    let seed = fold_seed(config.seed);
    let phase_scale = ds.meta.frames_per_cycle as f64 / problems.len().max(1) as f64;
    let work = format!(
        "{} phases, {} particles",
        problems.len(),
        config.swarm.particles
    );
    let ms = time_ms(cfg.repeat, || {
        crate::par::map(&problems, |(k, m)| {
            pso::solve_phase(config.rotation, m, &config.swarm, seed, *k)
        });
        Ok(())
    })?;
    push("swarm", "cpu", work.clone(), ms, Some(phase_scale));
    if let Some(g) = gpu {
        let ms = time_ms(cfg.repeat, || {
            g.kernels
                .swarm
                .run(g.ctx, config.rotation, &config.swarm, seed, &problems)
                .map(|_| ())
        })?;
        push("swarm", "gpu", work, ms, Some(phase_scale));
    }

    // A whole recalibration: detection, identities, chain, swarm and refinement; then the
    // same with the shared parameters (offset, lag) estimated and applied.
    for (stage, estimate) in [
        ("cycle", EstimateMode::None),
        ("cycle+estimate", EstimateMode::Auto),
    ] {
        progress(stage);
        let config = CalibrationConfig { estimate, ..config };
        let work = format!(
            "{frames} frames detected + {} phases solved and refined{}",
            phases.len(),
            if estimate == EstimateMode::None {
                ""
            } else {
                " + offset and lag estimated"
            }
        );
        let ms = time_ms(cfg.repeat, || {
            recalibrate(&ds, &config, Backend::Cpu).map(|_| ())
        })?;
        push(stage, "cpu", work.clone(), ms, Some(per_cycle));
        if let Some(g) = gpu {
            let backend = Backend::Gpu {
                ctx: g.ctx,
                kernels: g.kernels,
            };
            let ms = time_ms(cfg.repeat, || {
                gpu_only(
                    stage,
                    &recalibrate(&ds, &config, backend)?.1,
                    &["markers", "swarm"],
                )
            })?;
            push(stage, "gpu", work, ms, Some(per_cycle));
        }
    }

    // One whole calibration, stage by stage, and the floor under the stages that read
    // every frame: a copy of the same bytes.
    progress("stages");
    let (stages, floor_frames_copy_ms) = stage_times(&ds, &config, cfg.repeat)?;

    // The paper's detector: ORB with 10 features per frame.
    progress("orb");
    let n = cfg.orb_frames.clamp(1, frames);
    let imgs = crate::par::try_map(&ds.frames[..n], |f| load_frame(&ds, f))?;
    let work = format!("{n} frames, ORB nfeatures 10");
    let orb_scale = cycle_frames as f64 / n as f64;
    let ms = time_ms(cfg.repeat, || {
        crate::par::map(&imgs, |img| crate::detect::orb::detect_and_compute(img, 10));
        Ok(())
    })?;
    push("orb10", "cpu", work.clone(), ms, Some(orb_scale));
    if let Some(g) = gpu {
        let refs: Vec<&crate::image::GrayImage> = imgs.iter().map(|a| a.as_ref()).collect();
        let ms = time_ms(cfg.repeat, || {
            let b = g.kernels.orb.detect_and_compute(g.ctx, &refs, 10)?;
            if b.on_cpu.is_empty() {
                Ok(())
            } else {
                Err(Error::Gpu(format!(
                    "bench orb10: {} frames fell back to the CPU",
                    b.on_cpu.len()
                )))
            }
        })?;
        push("orb10", "gpu", work, ms, Some(orb_scale));
    }

    // Reading the recording: as a folder's tables and PNGs, and as two PLUS recordings read
    // in place (compressed, as PLUS writes them), each read and every frame's pixels decoded.
    progress("read");
    let folder =
        ReadFolder(std::env::temp_dir().join(format!("sonocal-bench-read-{}", std::process::id())));
    std::fs::create_dir_all(&folder.0).map_err(|e| Error::io(&folder.0, e))?;
    let (tables, plus) = (folder.0.join("tables"), folder.0.join("plus"));
    crate::io::dataset::write_dataset(&tables, false, &ds, &nop)?;
    crate::io::recordings::write_plus_dataset(&plus, false, &ds, true)?;
    let read = |dir: &std::path::Path| -> Result<()> {
        let d = crate::io::dataset::read_dataset(dir)?;
        crate::par::try_map(&d.frames, |f| load_frame(&d, f).map(|_| ()))?;
        Ok(())
    };
    let ms_tables = time_ms(cfg.repeat, || read(&tables))?;
    let ms_plus = time_ms(cfg.repeat, || read(&plus))?;
    push(
        "read-tables",
        "cpu",
        format!(
            "{frames} frames: dataset.json, frames.csv, poses.csv, truth.json, every PNG decoded"
        ),
        ms_tables,
        Some(per_cycle),
    );
    push(
        "read-plus",
        "cpu",
        format!(
            "the same as two PLUS recordings per curve (video + tracker, compressed), read in place: {:.2}× the tables",
            ms_plus / ms_tables
        ),
        ms_plus,
        Some(per_cycle),
    );
    drop(folder);

    // What one submission costs with nothing in it.
    if let Some(g) = gpu {
        progress("submission");
        let ms = time_ms(cfg.repeat.max(20), || {
            let enc = g.ctx.encoder("empty");
            g.ctx.submit(enc);
            g.ctx.wait()
        })?;
        push(
            "submission",
            "gpu",
            "one empty submission and wait".into(),
            ms,
            None,
        );
    }

    let transport = if cfg.transport_samples > 0 {
        progress("transport");
        let rate_hz = 500.0;
        let names = sonocal_ipc::Names::new(&format!("sonocal-bench-{}", std::process::id()));
        let lat = crate::live::stream::transport_latency(&names, cfg.transport_samples, rate_hz)?;
        let (futex, datagram) = crate::live::stream::wake_floor(cfg.transport_samples, rate_hz)?;
        Some(Transport {
            samples: lat.len(),
            rate_hz,
            latency: Latency::of(&lat),
            floor_futex: Latency::of(&futex),
            floor_unix_datagram: Latency::of(&datagram),
        })
    } else {
        None
    };

    let igtl = if cfg.transport_samples > 0 {
        progress("igtl");
        let names = sonocal_ipc::Names::new(&format!("sonocal-bench-igtl-{}", std::process::id()));
        let m = crate::live::stream::igtl_bridge(&names, cfg.transport_samples, 100.0)?;
        let ms = |ns: u64| ns as f64 * 1e-6;
        // Phases at 5 kHz, then (beside a stalled client) unpaced until it is dropped.
        let calls = 5 * cfg.transport_samples;
        let result_server = crate::live::stream::result_server_costs(calls, 5000.0)?
            .into_iter()
            .map(|(clients, costs, dropped_slow)| ResultServerRow {
                clients,
                calls: costs.len(),
                cost: Latency::of(&costs),
                dropped_slow,
            })
            .collect();
        Some(IgtlBench {
            decode_ms_median: ms(m.decode_ns[m.decode_ns.len() / 2]),
            decode_ms_max: m.decode_ns.last().map_or(f64::NAN, |&v| ms(v)),
            frames: m.frames,
            frames_per_s: m.received as f64 / m.seconds.max(1e-9),
            frames_lost: m.lost,
            rate_hz: m.rate_hz,
            latency: Latency::of(&m.latency_ns),
            result_server,
        })
    } else {
        None
    };

    if let Some(row) = rows
        .iter_mut()
        .find(|r| r.stage == "markers" && r.backend == "cpu")
    {
        row.work = format!(
            "{}; {:.1}× copying the frames' bytes ({floor_frames_copy_ms:.2} ms)",
            row.work,
            row.ms_per_run / floor_frames_copy_ms
        );
    }
    Ok(BenchReport {
        format: "sonocal-bench-1",
        machine: Machine {
            cpu: cpu_name(),
            cores: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1),
            gpu_adapter: gpu.map(|g| g.ctx.describe()),
            gpu_is_software: gpu
                .is_some_and(|g| g.ctx.adapter_info.device_type == wgpu::DeviceType::Cpu),
        },
        seed: cfg.seed,
        repeat: cfg.repeat,
        frames_per_cycle: cycle_frames,
        rows,
        stages,
        floor_frames_copy_ms,
        transport,
        igtl,
    })
}

/// The report as a text table.
pub fn table(r: &BenchReport) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "CPU: {} ({} cores)", r.machine.cpu, r.machine.cores);
    match &r.machine.gpu_adapter {
        Some(a) if r.machine.gpu_is_software => {
            let _ = writeln!(
                s,
                "GPU: {a} — a software renderer: its times are this machine's CPU"
            );
        }
        Some(a) => {
            let _ = writeln!(s, "GPU: {a}");
        }
        None => {
            let _ = writeln!(s, "GPU: none");
        }
    }
    let _ = writeln!(
        s,
        "median of {} runs after a warm-up; a cycle = {} frames + 90 phases; GPU/CPU = GPU time ÷ CPU time\n",
        r.repeat, r.frames_per_cycle
    );
    let _ = writeln!(
        s,
        "{:<14} {:<4} {:>10} {:>10} {:>11} {:>10} {:>8}  work",
        "stage", "on", "ms/run", "ms/frame", "ms/cycle", "frames/s", "GPU/CPU"
    );
    let opt = |v: Option<f64>, prec: usize| v.map_or("-".to_string(), |x| format!("{x:.prec$}"));
    for row in &r.rows {
        let _ = writeln!(
            s,
            "{:<14} {:<4} {:>10.3} {:>10} {:>11} {:>10} {:>8}  {}",
            row.stage,
            row.backend,
            row.ms_per_run,
            opt(row.ms_per_frame, 4),
            opt(row.ms_per_cycle, 2),
            opt(row.frames_per_s, 0),
            opt(row.gpu_over_cpu, 2),
            row.work
        );
    }
    for on in ["cpu", "gpu"] {
        let ms = |stage: &str| {
            r.rows
                .iter()
                .find(|row| row.stage == stage && row.backend == on)
                .map(|row| row.ms_per_run)
        };
        if let (Some(a), Some(b)) = (ms("cycle"), ms("cycle+estimate")) {
            let _ = writeln!(
                s,
                "estimating the offset and lag ({on}): {:.2}× the recalibration without it",
                b / a
            );
        }
    }
    stages::table(r, &mut s);
    if let Some(t) = &r.transport {
        let _ = writeln!(
            s,
            "\ntransport (iceoryx2, 640×480 frame, send → subscriber holds it, {} frames at {} Hz): p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs",
            t.samples, t.rate_hz, t.latency.p50_us, t.latency.p99_us, t.latency.max_us
        );
        for (what, l) in [
            ("futex (park/unpark)", t.floor_futex),
            ("unix datagram socket", t.floor_unix_datagram),
        ] {
            let _ = writeln!(
                s,
                "  floor, waking a sleeping thread through a {what}, no iceoryx2: p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs",
                l.p50_us, l.p99_us, l.max_us
            );
        }
    }
    if let Some(g) = &r.igtl {
        let _ = writeln!(
            s,
            "\nOpenIGTLink bridge (igtl-acquire, 640×480 IMAGE → shared memory): decode {:.3} ms per frame (slowest run {:.3}); localhost unpaced {:.0} frames/s over {} frames, {} lost; at {} Hz server write → subscriber p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs",
            g.decode_ms_median, g.decode_ms_max, g.frames_per_s, g.frames, g.frames_lost,
            g.rate_hz, g.latency.p50_us, g.latency.p99_us, g.latency.max_us
        );
        for row in &g.result_server {
            let _ = writeln!(
                s,
                "  serve --igtl-listen, publishing a phase ({}, {} calls{}): p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs; {} dropped as slow",
                row.clients, row.calls, if row.clients.contains("unpaced") { "" } else { " at 5 kHz" },
                row.cost.p50_us, row.cost.p99_us, row.cost.max_us, row.dropped_slow
            );
        }
    }
    s
}
