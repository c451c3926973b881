//! The tools beside the main job: `bench`, `orb`, `paper`.

use std::path::Path;

use anyhow::Context;
use serde_json::json;

use sonocal::calibrate::GpuKernels;
use sonocal::detect::orb;
use sonocal::geometry::describe_rotation;
use sonocal::gpu::GpuContext;
use sonocal::io;
use sonocal::report::paper;

use super::{gpu_context, write_json, BackendArg};

pub(super) fn cmd_bench(
    json_out: Option<&Path>,
    backend: BackendArg,
    repeat: usize,
    orb_frames: usize,
    seed: u64,
) -> anyhow::Result<()> {
    // Unlike `auto` elsewhere, the bench takes a software adapter too: comparing is its job.
    let ctx = match backend {
        BackendArg::Cpu => None,
        BackendArg::Gpu => {
            Some(GpuContext::new().map_err(|e| anyhow::anyhow!("--backend gpu: {e}"))?)
        }
        BackendArg::Auto => match GpuContext::new() {
            Ok(ctx) => Some(ctx),
            Err(e) => {
                eprintln!("bench: CPU only ({e})");
                None
            }
        },
    };
    let kernels = match &ctx {
        Some(ctx) => Some(GpuKernels::new(ctx)?),
        None => None,
    };
    let gpu = ctx
        .as_ref()
        .zip(kernels.as_ref())
        .map(|(ctx, kernels)| sonocal::bench::BenchGpu { ctx, kernels });
    let cfg = sonocal::bench::BenchConfig {
        seed,
        repeat,
        orb_frames,
        ..Default::default()
    };
    let report = sonocal::bench::run(&cfg, gpu, &|stage| eprintln!("bench: {stage}"))?;
    print!("{}", sonocal::bench::table(&report));
    if let Some(p) = json_out {
        write_json(p, &serde_json::to_value(&report)?)?;
        println!("→ {}", p.display());
    }
    Ok(())
}

pub(super) fn cmd_orb(
    image: &Path,
    nfeatures: usize,
    json_out: &Path,
    backend_arg: BackendArg,
) -> anyhow::Result<()> {
    let img = io::png::read_gray8(image)?;
    let r = match gpu_context(backend_arg)? {
        Some(ctx) => {
            let mut b = sonocal::gpu::orb::OrbKernel::new(&ctx)?.detect_and_compute(
                &ctx,
                &[&img],
                nfeatures,
            )?;
            b.results.pop().context("the GPU returned no result")?
        }
        None => orb::detect_and_compute(&img, nfeatures),
    };
    let kps: Vec<_> = r
        .keypoints
        .iter()
        .map(|k| json!({"x": k.x, "y": k.y, "size": k.size, "angle": k.angle, "response": k.response, "octave": k.octave}))
        .collect();
    let desc: Vec<String> = r
        .descriptors
        .iter()
        .map(|d| d.iter().map(|b| format!("{b:02x}")).collect())
        .collect();
    write_json(
        json_out,
        &json!({ "image": image.display().to_string(), "nfeatures": nfeatures, "keypoints": kps, "descriptors": desc }),
    )?;
    println!("{} keypoints → {}", r.keypoints.len(), json_out.display());
    Ok(())
}

pub(super) fn cmd_paper(seed: u64) -> anyhow::Result<()> {
    println!(
        "The paper's worked example (Tables 1–2, NDI poses and bracket of §6.1, p = {} mm).",
        paper::PROBE_THICKNESS_MM
    );
    println!("Printed solution B = (7.2°, 0.052, 0.044, 0.011); the paper stops at F ≤ 0.001 (eq. 12, mm²).\n");
    println!(
        " {:<44} | {:<8} | {:<7} | {:>12} | {:>12} | {:>12} | solution",
        "reading", "rotation", "fitness", "F at B", "F swarm", "F refined"
    );
    let runs = paper::run_all(seed);
    for r in &runs {
        let s = &r.solution;
        let (theta, axis, _) = describe_rotation(r.rotation, &s.params);
        let fb = r
            .fitness_at_printed_b
            .map(|f| format!("{f:12.4e}"))
            .unwrap_or_else(|| format!("{:>12}", "—"));
        println!(
            " {:<44} | {:<8} | {:<7} | {fb} | {:12.4e} | {:12.4e} | θ {:.3}°, axis ({:.3}, {:.3}, {:.3}), stop {}",
            r.reading.label(),
            r.rotation.name(),
            r.fitness.name(),
            s.fitness_swarm,
            s.fitness,
            theta.to_degrees(),
            axis[0],
            axis[1],
            axis[2],
            s.stop.name()
        );
    }
    let target = 1e-3; // the paper's stop rule (§5 item 6)
    let at_b = runs
        .iter()
        .filter_map(|r| r.fitness_at_printed_b)
        .fold(f64::INFINITY, f64::min);
    let best = runs
        .iter()
        .map(|r| r.solution.fitness)
        .fold(f64::INFINITY, f64::min);
    println!();
    if at_b > target && best > target {
        println!("Under neither reading does F reach {target} at the printed B (lowest {at_b:.4e}) or anywhere the");
        println!("solvers find (lowest {best:.4e}): the printed inputs do not reproduce the printed solution (erratum E4, docs/model.md).");
    } else {
        println!("F reaches {target}: at the printed B {at_b:.4e}, best found {best:.4e}.");
    }
    Ok(())
}
