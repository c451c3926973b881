//! The live-stack commands: `acquire`, `serve`, `demo --live`.

use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context};
use serde_json::json;

use sonocal::calibrate::CalibrationConfig;
use sonocal::io::{self, dataset::read_dataset};
use sonocal::live::LiveEngine;
use sonocal::report;
use sonocal::sim::{self, Fidelity, SimConfig};

use super::demo::{demo_folder, measured_row, simulate_phantom};
use super::{gpu_backend, write_json, BackendArg};

#[allow(clippy::too_many_arguments)]
pub(super) fn cmd_acquire(
    dataset: Option<&Path>,
    simulate: bool,
    cycles: u32,
    seed: u64,
    frames: bool,
    poses: bool,
    rate: sonocal::live::stream::Rate,
    repeat: u32,
    service: &str,
) -> anyhow::Result<()> {
    use sonocal::live::stream::{acquire, Stream};
    let ds = match (dataset, simulate) {
        (Some(p), false) => io::convert::read_any(p, None)?,
        (None, true) => sim::simulate(&SimConfig::new(Fidelity::Realistic, cycles, seed), &|| {}),
        (Some(_), true) => bail!("give a dataset folder or --simulate, not both"),
        (None, false) => bail!("give a dataset folder or --simulate"),
    };
    let names = sonocal::stream_names(service);
    let streams: Vec<Stream> = match (frames, poses) {
        (true, false) => vec![Stream::Frames],
        (false, true) => vec![Stream::Poses],
        _ => vec![Stream::Frames, Stream::Poses],
    };
    let reports = std::thread::scope(|sc| {
        let handles: Vec<_> = streams
            .iter()
            .map(|&st| {
                let (ds, names) = (&ds, &names);
                sc.spawn(move || (st, acquire(ds, names, st, rate, repeat)))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .map_err(|_| anyhow::anyhow!("an acquisition thread panicked"))
            })
            .collect::<anyhow::Result<Vec<_>>>()
    })?;
    for (st, r) in reports {
        let r = r?;
        eprintln!(
            "acquire {st:?}: {} samples in {:.2} s ({:.0}/s){}",
            r.sent,
            r.seconds,
            r.sent as f64 / r.seconds.max(1e-9),
            if r.interrupted { ", interrupted" } else { "" }
        );
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
pub(super) fn cmd_serve(
    meta: &Path,
    service: &str,
    cycles: Option<u64>,
    idle_exit: Option<f64>,
    cfg: CalibrationConfig,
    json_out: Option<&Path>,
    backend: BackendArg,
    igtl_listen: Option<&str>,
) -> anyhow::Result<()> {
    use sonocal::live::stream::Console;
    let meta = super::read_meta_said(meta)?;
    let fpc = meta.frames_per_cycle;
    // Everything serve says goes through the console: a terminal nobody reads never
    // stalls the engine, and a flood of rejections is a count per second.
    let console = Console::stderr();
    let r = serve_with(
        meta,
        fpc,
        &console,
        service,
        cycles,
        idle_exit,
        cfg,
        json_out,
        backend,
        igtl_listen,
    );
    if let Err(e) = &r {
        console.line(format!("error: {}", format!("{e:#}").replace('\n', " ")));
    }
    console.finish(std::time::Duration::from_secs(2));
    r.map_err(|_| anyhow::anyhow!(super::ALREADY_SAID))
}

#[allow(clippy::too_many_arguments)]
fn serve_with(
    meta: sonocal::DatasetMeta,
    fpc: u32,
    console: &sonocal::live::stream::Console,
    service: &str,
    cycles: Option<u64>,
    idle_exit: Option<f64>,
    cfg: CalibrationConfig,
    json_out: Option<&Path>,
    backend: BackendArg,
    igtl_listen: Option<&str>,
) -> anyhow::Result<()> {
    use sonocal::live::stream::{serve, ResultServer, ServeEvent, ServeStop};
    let mut igtl = match igtl_listen {
        Some(a) => {
            let log = console.clone();
            let s = ResultServer::bind(
                &super::igtl::listen_addr(a),
                std::sync::Arc::new(move |m: &str| log.event("serve", m)),
            )?;
            console.line(format!("serve: OpenIGTLink results on {}", s.local_addr()));
            Some(s)
        }
        None => None,
    };
    let stop = ServeStop {
        cycles,
        idle: idle_exit.map(std::time::Duration::from_secs_f64),
    };
    let mut engine = live_engine(meta, cfg, backend)?;
    if json_out.is_some() {
        engine.keep_history();
    }
    let (counts, engine) = serve(
        engine,
        &sonocal::stream_names(service),
        stop,
        &mut || {
            console.line(format!(
                "serve: waiting on {service}/frames and {service}/poses"
            ))
        },
        &mut |e| match e {
            ServeEvent::Cycle(c, m) => {
                console.line(c.to_string());
                if let Some(s) = &mut igtl {
                    s.cycle(m, fpc, sonocal_ipc::wall_ns());
                }
            }
            ServeEvent::Rejected(kind, r) => console.event_of("rejected", kind, r),
            ServeEvent::DeadNodes(n) => {
                console.line(format!("serve: {n} dead publisher node(s) cleaned up"))
            }
            ServeEvent::Fallback(why) => console.line(format!("serve: {why}")),
            ServeEvent::Phase(_, m) => {
                if let Some(s) = &mut igtl {
                    s.phase(m);
                }
            }
        },
    )?;
    if let Some(s) = igtl.take() {
        let n = s.counts();
        // Dropping the server lets what is queued go out (up to a second) and closes it.
        drop(s);
        console.line(format!(
            "serve: OpenIGTLink: {} clients, {} refused (too many), {} dropped as slow, {} gone, {} messages sent",
            n.clients, n.refused, n.dropped_slow, n.closed, n.messages
        ));
    }
    console.line(format!(
        "serve: {} frames, {} poses, {} phases, {} cycles; {} dropped, {} tracker samples dropped, {} rejected, {} publisher restarts, {} bad sample numbers; shed by the engine's bounds: {} tracker samples, {} unpaired frames, {} kept phases; {:.0} frames/s over {:.1} s of input",
        counts.frames, counts.poses, counts.phases, counts.cycles, counts.dropped, counts.poses_dropped, counts.rejected, counts.restarts, counts.bad_sample_numbers,
        counts.poses_shed, counts.unpaired_shed, counts.history_shed,
        counts.frames as f64 / counts.active_s.max(1e-9), counts.active_s
    ));
    if let Some(out) = json_out {
        let cal = engine.calibration(None).context("no history kept")?;
        if !cal.phases.iter().any(|p| p.solution.is_some()) {
            bail!(
                "{}: not written: no phase was recalibrated ({} frames and {} tracker samples received)",
                out.display(),
                counts.frames,
                counts.poses
            );
        }
        let mut v = report::result_json(engine.dataset(), &cal);
        v["live"] = json!(counts);
        write_json(out, &v)?;
        console.line(format!(
            "serve: {} phases → {}",
            cal.phases.len(),
            out.display()
        ));
    }
    Ok(())
}

/// `demo --live`: the acquisition processes (frames, tracker) as children, the engine in
/// this process, real time; every child is stopped and waited for before returning.
pub(super) fn cmd_demo_live(
    out: &Path,
    force: bool,
    seed: u64,
    cycles: u32,
    keep_data: bool,
    backend: BackendArg,
) -> anyhow::Result<()> {
    use sonocal::live::stream::{serve, Console, ServeEvent, ServeStop};
    let start = Instant::now();
    // SIGINT/SIGTERM: the simulation and the engine stop between steps, the children are
    // stopped, and nothing is written.
    sonocal::catch_interrupts();
    let console = Console::stderr();
    let data_dir = demo_folder(out, keep_data, "sonocal-demo-live")?;
    println!("sonocal demo --live: simulated realistic phantom, {cycles} cycles × 2 sequences × 90 frames, seed {seed}, in real time over iceoryx2");
    simulate_phantom(&data_dir, force || !keep_data, cycles, seed)?;
    let exe = std::env::current_exe().context("locating the sonocal executable")?;
    let service = format!("sonocal-demo-{}", std::process::id());
    let mut children: Vec<std::process::Child> = Vec::new();
    let mut spawn_error: Option<anyhow::Error> = None;
    let mut latencies: Vec<f64> = Vec::new();
    let result = (|| -> anyhow::Result<()> {
        let ds = read_dataset(&data_dir)?;
        let cfg = CalibrationConfig {
            seed,
            ..CalibrationConfig::default()
        };
        let stop = ServeStop {
            cycles: Some(cycles as u64),
            idle: Some(std::time::Duration::from_secs(10)),
        };
        let mut engine = live_engine(ds.meta.clone(), cfg, backend)?;
        engine.keep_history();
        let (counts, engine) = serve(
            engine,
            &sonocal::stream_names(&service),
            stop,
            &mut || {
                for what in ["--frames", "--poses"] {
                    let c = std::process::Command::new(&exe)
                        .arg("acquire")
                        .arg(&data_dir)
                        .args([what, "--rate", "real", "--service", &service])
                        .args(["--exit-with-parent", &std::process::id().to_string()])
                        .stderr(std::process::Stdio::null())
                        .spawn();
                    match c {
                        Ok(c) => children.push(c),
                        Err(e) => {
                            spawn_error =
                                Some(anyhow::anyhow!("starting the acquisition process: {e}"))
                        }
                    }
                }
            },
            &mut |e| match e {
                ServeEvent::Phase(_, m) => latencies.push(m.latency_ns as f64 * 1e-6),
                ServeEvent::Cycle(c, _) => println!("  published {c}"),
                ServeEvent::Rejected(kind, r) => console.event_of("rejected", kind, r),
                ServeEvent::Fallback(why) => console.line(why),
                ServeEvent::DeadNodes(_) => {}
            },
        )?;
        if let Some(e) = spawn_error.take() {
            return Err(e);
        }
        if counts.interrupted || sonocal_ipc::stop_requested() {
            bail!("interrupted: nothing written");
        }
        if counts.phases == 0 {
            bail!(
                "no phase was recalibrated ({} frames and {} tracker samples arrived): nothing written",
                counts.frames,
                counts.poses
            );
        }
        let cal = engine.calibration(Some(&ds)).context("no history kept")?;
        latencies.sort_by(f64::total_cmp);
        let pct = |q: f64| {
            latencies
                .get(((latencies.len() as f64 - 1.0) * q).round() as usize)
                .copied()
                .unwrap_or(f64::NAN)
        };
        println!(
            "\nlive: {} frames, {} tracker samples, {} phases, {} cycles; {} frames dropped, {} rejected; latency frame → result p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
            counts.frames, counts.poses, counts.phases, counts.cycles, counts.dropped, counts.rejected,
            pct(0.5), pct(0.99), latencies.last().copied().unwrap_or(f64::NAN)
        );
        println!();
        print!("{}", report::summary(&cal));
        println!();
        print!(
            "{}",
            report::table3(&cal.evaluation.markers, &cal.evaluation.leave_one_phase_out)
        );
        let mut rows = report::paper_table4();
        let name = "this engine, live over iceoryx2: markers, full fitness, unit rotation";
        rows.push(measured_row(name, &cal, "leave-one-phase-out"));
        rows.push(measured_row(name, &cal, "cross-cycle"));
        println!();
        print!("{}", report::table4(&rows));
        let json_path = out.join("result_live.json");
        let mut value = report::result_json(&ds, &cal);
        value["live"] = json!(counts);
        value["live"]["latency_ms_p50"] = json!(pct(0.5));
        value["live"]["latency_ms_p99"] = json!(pct(0.99));
        write_json(&json_path, &value)?;
        println!("\nwrote {}", json_path.display());
        Ok(())
    })();
    // Nothing is left running: the acquisition processes have finished, or are asked to
    // end (SIGTERM: their iceoryx2 nodes are removed) and, after 5 s, killed.
    for c in &mut children {
        if matches!(c.try_wait(), Ok(None)) {
            sonocal_ipc::terminate(c.id());
            let until = Instant::now() + std::time::Duration::from_secs(5);
            while matches!(c.try_wait(), Ok(None)) && Instant::now() < until {
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            if matches!(c.try_wait(), Ok(None)) {
                let _ = c.kill();
            }
        }
        let _ = c.wait();
    }
    if !keep_data {
        let _ = std::fs::remove_dir_all(&data_dir);
    }
    console.finish(std::time::Duration::from_secs(2));
    result?;
    println!(
        "demo --live finished in {:.1} s",
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The live engine for `meta`, on the GPU when `backend` asks for one.
fn live_engine(
    meta: sonocal::DatasetMeta,
    cfg: CalibrationConfig,
    backend: BackendArg,
) -> anyhow::Result<LiveEngine> {
    LiveEngine::supports(&meta).map_err(anyhow::Error::msg)?;
    let mut engine = LiveEngine::new(meta, cfg);
    if let Some(gpu) = gpu_backend(backend)? {
        engine.use_gpu(gpu);
    }
    Ok(engine)
}
