//! The `sonocal` command line (README): `cli.rs` its grammar, `outputs.rs` the output
//! policy, this file the dispatch and `calibrate`/`simulate`, one file per family of the
//! other commands. Uses the library only.

use std::path::Path;
use std::process::ExitCode;

use anyhow::bail;
use indicatif::{ProgressBar, ProgressStyle};

use sonocal::calibrate::{
    calibrate_detected_on, detect_frames_on, Backend, Calibration, CalibrationConfig, GpuBackend,
    Progress,
};
use sonocal::detect::markers::Detector;
use sonocal::geometry::RotationMode;
use sonocal::gpu::GpuContext;
use sonocal::io;
use sonocal::recording::Dataset;
use sonocal::report;
use sonocal::sim::{self, Fidelity, SimConfig};
use sonocal::solve::FitnessMode;

mod cli;
mod demo;
mod igtl;
mod live;
mod outputs;
mod plus;
mod temporal;
mod tools;
mod values;

use clap::Parser;
use cli::{
    BackendArg, Cli, Command, DetectorArg, FidelityArg, FitnessArg, MethodArgs, RigArgs,
    RotationArg,
};
use demo::cmd_demo;
use live::{cmd_acquire, cmd_demo_live, cmd_serve};
use plus::{read_input, read_meta_said};
use tools::{cmd_bench, cmd_orb, cmd_paper};

fn bar(len: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len as u64);
    if let Ok(style) = ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} {elapsed}") {
        pb.set_style(style.progress_chars("=> "));
    }
    pb.set_message(what.to_string());
    pb
}

/// The GPU and the calibration's kernels, when the backend asks for one.
fn gpu_backend(b: BackendArg) -> anyhow::Result<Option<GpuBackend>> {
    let Some(ctx) = gpu_context(b)? else {
        return Ok(None);
    };
    Ok(Some(GpuBackend::new(ctx)?))
}

/// Opens the adapter the backend asks for: `gpu` without an adapter is an error, `auto`
/// takes a hardware adapter and says which it took. Each command then builds only the
/// kernels it runs.
fn gpu_context(b: BackendArg) -> anyhow::Result<Option<GpuContext>> {
    match b {
        BackendArg::Cpu => Ok(None),
        BackendArg::Gpu => {
            let ctx = GpuContext::new().map_err(|e| anyhow::anyhow!("--backend gpu: {e}"))?;
            eprintln!("backend: gpu on {}", ctx.describe());
            Ok(Some(ctx))
        }
        BackendArg::Auto => match GpuContext::new() {
            // A software rasteriser (lavapipe) is slower than the CPU path: auto skips it.
            Ok(ctx) if ctx.adapter_info.device_type == wgpu::DeviceType::Cpu => {
                eprintln!("backend: cpu (auto: only the software adapter {} was found; --backend gpu uses it)", ctx.describe());
                Ok(None)
            }
            Ok(ctx) => {
                eprintln!("backend: gpu on {} (auto)", ctx.describe());
                Ok(Some(ctx))
            }
            Err(e) => {
                eprintln!("backend: cpu (auto: {e})");
                Ok(None)
            }
        },
    }
}

fn config(m: MethodArgs, refine: bool) -> CalibrationConfig {
    CalibrationConfig {
        detector: match m.detector {
            DetectorArg::Markers => Detector::Markers,
            DetectorArg::Orb => Detector::Orb,
        },
        fitness: match m.fitness {
            FitnessArg::Paper => FitnessMode::Paper,
            FitnessArg::Full => FitnessMode::Full,
        },
        rotation: match m.rotation {
            RotationArg::Paper => RotationMode::Paper,
            RotationArg::Unit => RotationMode::Unit,
        },
        seed: m.seed,
        refine,
        estimate: m.estimate,
        ..CalibrationConfig::default()
    }
}

fn run_calibration(
    ds: &Dataset,
    cfg: &CalibrationConfig,
    gpu: &Option<GpuBackend>,
) -> anyhow::Result<Calibration> {
    let fb = bar(ds.frames.len(), "markers");
    let detections = detect_frames_on(ds, cfg, Backend::from(gpu.as_ref()), &|| fb.inc(1))?;
    fb.finish_and_clear();
    let pb = bar(ds.frames.len() / 2, "phases");
    let cal = calibrate_detected_on(
        ds,
        cfg,
        &detections,
        Backend::from(gpu.as_ref()),
        &Progress {
            frame: None,
            phase: Some(&|| pb.inc(1)),
        },
    )?;
    pb.finish_and_clear();
    if let Some(f) = &cal.backend.fallback {
        eprintln!("warning: {f}");
    }
    // A calibration that solved no phase is no calibration: an error, not a result of
    // nulls behind exit 0.
    if !cal.phases.iter().any(|p| p.solution.is_some()) {
        let markers: usize = cal.frames.iter().map(|f| f.markers.len()).sum();
        let found: usize = cal.frames.iter().map(|f| f.found()).sum();
        bail!(
            "no phase could be solved: the {} detector found {found} of the {markers} markers dataset.json expects in {} frames; check markers_mm, the image geometry and ball_radius_mm against the frames",
            cfg.detector.name(),
            cal.frames.len(),
        );
    }
    Ok(cal)
}

/// A usage error found after the command line was parsed (a combination of options, a
/// value only the rig can judge): exit 2, as clap's own.
#[derive(Debug)]
pub(crate) struct Usage(pub String);

impl std::fmt::Display for Usage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Usage {}

/// `Err(Usage(msg))`.
pub(crate) fn usage<T>(msg: impl Into<String>) -> anyhow::Result<T> {
    Err(Usage(msg.into()).into())
}

/// The error of a command that has said its error itself (through its console).
pub(crate) const ALREADY_SAID: &str = "(said above)";

fn write_json(path: &Path, value: &serde_json::Value) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    io::write_atomic(path, text.as_bytes())?;
    Ok(())
}

fn sim_config(
    fidelity: FidelityArg,
    cycles: u32,
    seed: u64,
    rig: &RigArgs,
) -> anyhow::Result<SimConfig> {
    let fidelity = match fidelity {
        FidelityArg::Ideal => Fidelity::Ideal,
        FidelityArg::Realistic => Fidelity::Realistic,
    };
    let Some(scenario) = sim::Scenario::parse(&rig.scenario) else {
        let names: Vec<&str> = sim::Scenario::ALL.iter().map(|s| s.name()).collect();
        return usage(format!(
            "--scenario {:?}: unknown (one of {})",
            rig.scenario,
            names.join(", ")
        ));
    };
    let mut cfg = scenario.config(fidelity, cycles, seed);
    if let Some(spec) = &rig.echo {
        cfg.ultrasound.echo = match cfg.ultrasound.echo.with_spec(spec) {
            Ok(e) => e,
            Err(e) => return usage(format!("--echo: {e}")),
        };
    }
    if let Some(l) = rig.lag {
        cfg.lag_s = l;
    }
    if let Some(r) = rig.ball_radius {
        cfg = cfg.with_ball_radius(r, r);
    }
    if let Some(r) = rig.nominal_radius {
        if !(r.is_finite() && r > 0.0 && r <= sonocal::recording::MAX_BALL_RADIUS_MM) {
            return usage(format!(
                "--nominal-radius {}: must be above 0 and at most 10 mm",
                sonocal::error::shown_number(r)
            ));
        }
        cfg.meta.ball_radius_mm = r;
    }
    if let Some(a) = rig.sweep {
        cfg.motion.sweep_mm = a;
    }
    if let Some(f) = rig.sweep_hz {
        cfg.motion.sweep_hz = f;
    }
    if let Some(path) = &rig.tissue {
        cfg.ultrasound.tissue = Some(std::sync::Arc::new(io::recordings::read_tissue(path)?));
    }
    if let Err(e) = cfg.validate() {
        return usage(e.to_string());
    }
    // What `calibrate` would refuse is not written: the rig's dataset.json, read back as
    // the reader reads it (a ball too large for its markers' spacing, too small for the
    // pixels, …).
    let text = io::dataset::meta_json(&cfg.meta);
    if let Err(e) = io::dataset::parse_meta(Path::new("dataset.json"), &text) {
        let why = e.to_string();
        let why = why.strip_prefix("dataset.json: ").unwrap_or(&why);
        return usage(format!(
            "this rig's dataset would be refused by calibrate: {why}"
        ));
    }
    Ok(cfg)
}

fn cmd_simulate(
    out: &Path,
    force: bool,
    fidelity: FidelityArg,
    cycles: u32,
    seed: u64,
    as_plus: bool,
    rig: &RigArgs,
) -> anyhow::Result<()> {
    if rig.scenario == TANK_SCENARIO {
        return simulate_tank(out, force, seed, rig);
    }
    let cfg = sim_config(fidelity, cycles, seed, rig)?;
    let fidelity = cfg.fidelity;
    // Irregular breaths make each curve as long as its own breaths.
    let motion = sonocal::sim::phantom::Motion::new(
        &cfg.meta,
        &cfg.motion,
        cfg.fidelity,
        cfg.cycles,
        cfg.seed,
    );
    let n = (motion.frames(1) + motion.frames(2)) as usize;
    let pb = bar(n, "simulate");
    let written = if as_plus {
        // In memory, then each curve's two files (a recording is written whole).
        let ds = sonocal::sim::simulate(&cfg, &|| pb.inc(1));
        io::recordings::write_plus_dataset(out, force, &ds, true)
    } else {
        io::dataset::simulate_to_folder(out, force, &cfg, &|| pb.inc(1))
    };
    pb.finish_and_clear();
    written?;
    println!(
        "wrote {} ({} frames, {} cycles, {:?}, seed {seed}, scenario {})",
        out.display(),
        n,
        cycles,
        fidelity,
        rig.scenario
    );
    let echo = cfg.echo_truth();
    println!(
        "echo: {}; balls {:.3} mm (dataset.json {:.3} mm), echo {:.4} mm above the centre; lag {:+.1} ms ({}); sweep {:.1} mm; wobble {:.2} mm, {:.2}°; sliding with the breath {:.2} mm, {:.2}°",
        cfg.ultrasound.echo.describe(),
        echo.ball_radius_mm,
        cfg.meta.ball_radius_mm,
        echo.echo_to_centre_mm,
        cfg.lag_s * 1e3,
        if sonocal::sim::declared(&cfg).tracker_lag_known == sonocal::recording::LagKnown::Unknown {
            "not in dataset.json"
        } else {
            "dataset.json gives tracker_lag_s"
        },
        cfg.motion.sweep_mm,
        cfg.motion.wobble_mm,
        cfg.motion.wobble_rad.to_degrees(),
        cfg.motion.slide_mm,
        cfg.motion.slide_rad.to_degrees(),
    );
    if let Some(t) = &cfg.ultrasound.tissue {
        println!(
            "tissue below the skin: {} ({} frames of {}×{}, median grey {}, each shown for {} s)",
            t.source,
            t.frames.len(),
            t.frames[0].width,
            t.frames[0].height,
            t.median_grey,
            sonocal::sim::tissue::HOLD_S
        );
    }
    Ok(())
}

/// The scenario `simulate` writes as a water-tank recording for `temporal`.
pub(crate) const TANK_SCENARIO: &str = "water-tank";

/// `simulate --scenario water-tank`: the video and tracker files of a water-tank
/// recording with the lag `--lag` (docs/simulator.md).
fn simulate_tank(out: &Path, force: bool, seed: u64, rig: &RigArgs) -> anyhow::Result<()> {
    let unused = [
        ("--echo", rig.echo.is_some()),
        ("--ball-radius", rig.ball_radius.is_some()),
        ("--nominal-radius", rig.nominal_radius.is_some()),
        ("--sweep", rig.sweep.is_some()),
        ("--sweep-hz", rig.sweep_hz.is_some()),
        ("--tissue", rig.tissue.is_some()),
    ];
    if let Some((name, _)) = unused.iter().find(|u| u.1) {
        return usage(format!(
            "{name} does not apply to --scenario {TANK_SCENARIO} (a water tank has no balls, no breast; --lag and --seed do)"
        ));
    }
    let cfg = sim::tank::TankConfig {
        seed,
        lag_s: rig.lag.unwrap_or(0.0),
        ..Default::default()
    };
    let rec = sim::tank::simulate_tank(&cfg);
    io::recordings::write_tank(out, force, &rec)?;
    println!(
        "wrote {} (water tank: {} frames at {} Hz over {} s, {} tracker samples at {} Hz; the frames stamped {:+.1} ms late, PLUS's TrackerLagSec {:+.1} ms; seed {seed})",
        out.display(),
        rec.frames.len(),
        cfg.frame_hz,
        cfg.seconds,
        rec.tracker.len(),
        cfg.tracker_hz,
        cfg.lag_s * 1e3,
        -cfg.lag_s * 1e3
    );
    Ok(())
}

/// What `calibrate` writes.
struct CalibrateOutputs<'a> {
    json: Option<&'a Path>,
    figure: Option<&'a Path>,
    export: Option<&'a Path>,
    force: bool,
}

fn cmd_calibrate(
    dataset: &Path,
    meta: Option<&Path>,
    backend_arg: BackendArg,
    cfg: CalibrationConfig,
    out: CalibrateOutputs<'_>,
) -> anyhow::Result<()> {
    let backend = gpu_backend(backend_arg)?;
    let ds = read_input(dataset, meta)?;
    for w in &ds.warnings {
        eprintln!("warning: {w}");
    }
    let cal = run_calibration(&ds, &cfg, &backend)?;
    print!("{}", report::summary(&cal));
    if let Some(p) = out.json {
        write_json(p, &report::result_json(&ds, &cal))?;
        println!("wrote {}", p.display());
    }
    if let Some(p) = out.figure {
        io::write_atomic(p, &report::theta_figure(&ds, &cal).png()?)?;
        println!("wrote {}", p.display());
    }
    if let Some(dir) = out.export {
        plus::export_calibration(dir, out.force, &ds, &cal)?;
    }
    // Last, after everything is written: whether to use it.
    print!("{}", report::verdict_lines(&cal.verdict));
    if cal.verdict.status == sonocal::calibrate::verdict::Status::Fail {
        return Err(NotUsable.into());
    }
    Ok(())
}

/// A calibration that ran and was written, but whose verdict is `fail`: exit 3.
#[derive(Debug)]
struct NotUsable;

impl std::fmt::Display for NotUsable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("the calibration is not usable (verdict fail, above)")
    }
}

impl std::error::Error for NotUsable {}

fn main() -> ExitCode {
    // Mesa's Vulkan driver prints "XDG_RUNTIME_DIR is invalid or not set" when the
    // adapter is probed without one (every `--backend auto` run), which reads as sonocal
    // failing. sonocal keeps nothing there; the temporary folder quiets it. Set before any
    // thread starts; children (demo --live) inherit it.
    if std::env::var_os("XDG_RUNTIME_DIR").is_none_or(|d| !Path::new(&d).is_dir()) {
        std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir());
    }
    let cli = Cli::parse();
    // Every output, checked before any work: a missing folder, a folder in a file's place,
    // a read-only place, an input named as an output or a file that is there without
    // --force is found now, not after a calibration, and nothing is written.
    if let Err(e) = cli.command.check_outputs(cli.force) {
        eprintln!("error: {e}");
        return ExitCode::from(1);
    }
    let force = cli.force;
    let r = match cli.command {
        Command::Demo {
            out,
            seed,
            cycles,
            keep_data,
            backend,
            live,
        } => {
            if live {
                cmd_demo_live(&out, force, seed, cycles, keep_data, backend)
            } else {
                cmd_demo(&out, force, seed, cycles, keep_data, backend)
            }
        }
        Command::Simulate {
            out,
            fidelity,
            cycles,
            seed,
            as_plus,
            rig,
        } => {
            sonocal::catch_interrupts();
            cmd_simulate(&out, force, fidelity, cycles, seed, as_plus, &rig)
        }
        Command::Calibrate {
            dataset,
            json,
            figure,
            backend,
            method,
            no_refine,
            meta,
            export,
        } => cmd_calibrate(
            &dataset,
            meta.as_deref(),
            backend,
            config(method, !no_refine),
            CalibrateOutputs {
                json: json.as_deref(),
                figure: figure.as_deref(),
                export: export.as_deref(),
                force,
            },
        ),
        Command::Convert {
            input,
            output,
            meta,
            uncompressed,
        } => {
            sonocal::catch_interrupts();
            plus::cmd_convert(&input, &output, meta.as_deref(), !uncompressed, force)
        }
        Command::Orb {
            image,
            nfeatures,
            json,
            backend,
        } => cmd_orb(&image, nfeatures, &json, backend),
        Command::Paper { seed } => cmd_paper(seed),
        Command::IgtlReplay {
            input,
            meta,
            listen,
            rate,
            image_device,
            probe_device,
            header_version,
        } => igtl::cmd_igtl_replay(&igtl::Replay {
            input: &input,
            meta: meta.as_deref(),
            listen: &listen,
            rate,
            image_device: &image_device,
            probe_device: &probe_device,
            version: header_version,
        }),
        Command::Acquire {
            dataset,
            simulate,
            cycles,
            seed,
            frames,
            poses,
            rate,
            repeat,
            service,
            exit_with_parent,
        } => {
            if let Some(pid) = exit_with_parent {
                sonocal::live::stream::exit_with_parent(pid);
            }
            cmd_acquire(
                dataset.as_deref(),
                simulate,
                cycles,
                seed,
                frames,
                poses,
                rate,
                repeat,
                &service,
            )
        }
        Command::Serve {
            meta,
            service,
            cycles,
            idle_exit,
            method,
            json,
            backend,
            igtl_listen,
        } => cmd_serve(
            &meta,
            &service,
            cycles,
            idle_exit,
            config(method, true),
            json.as_deref(),
            backend,
            igtl_listen.as_deref(),
        ),
        Command::IgtlAcquire {
            meta,
            connect,
            service,
            image_device,
            probe_device,
            sequence,
            trust_dataset_spacing,
            silence,
            give_up,
        } => igtl::cmd_igtl_acquire(
            &meta,
            &service,
            sonocal::live::stream::IgtlSource {
                connect,
                image_device,
                probe_device,
                sequence,
                check_spacing: !trust_dataset_spacing,
                silence: std::time::Duration::from_secs_f64(silence),
                give_up: give_up.map(std::time::Duration::from_secs_f64),
            },
        ),
        Command::Detect {
            input,
            json,
            config,
            reference,
        } => plus::cmd_detect(&input, &json, config.as_deref(), reference.as_deref()),
        Command::Nwire {
            config,
            calibration,
            validation,
            json,
            baseline,
            itk,
        } => plus::cmd_nwire(
            &config,
            &calibration,
            &validation,
            &json,
            baseline.as_deref(),
            itk.as_deref(),
        ),
        Command::Temporal {
            video,
            tracker,
            probe_transform,
            max_lag,
            clip,
            json,
            figure,
        } => temporal::cmd_temporal(&temporal::TemporalArgs {
            video: &video,
            tracker: tracker.as_deref(),
            probe_transform: probe_transform.as_deref(),
            max_lag_s: max_lag,
            clip,
            json: json.as_deref(),
            figure: figure.as_deref(),
        }),
        Command::Compare { plus, seed, json } => {
            plus::cmd_compare(plus.as_deref(), seed, json.as_deref())
        }
        Command::Watch { service, phases } => {
            sonocal::live::stream::watch(&sonocal::stream_names(&service), phases, &mut |l| {
                println!("{l}")
            })
            .map(|_| ())
            .map_err(Into::into)
        }
        Command::Bench {
            json,
            backend,
            repeat,
            orb_frames,
            seed,
        } => cmd_bench(json.as_deref(), backend, repeat, orb_frames, seed),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.to_string() == ALREADY_SAID => ExitCode::from(1),
        Err(e) if e.downcast_ref::<NotUsable>().is_some() => ExitCode::from(3),
        Err(e) if e.downcast_ref::<Usage>().is_some() => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
        Err(e) => {
            eprintln!("error: {}", format!("{e:#}").replace('\n', " "));
            ExitCode::from(1)
        }
    }
}
