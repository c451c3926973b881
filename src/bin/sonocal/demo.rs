//! `sonocal demo`: the main job on the simulated phantom.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use serde_json::json;

use sonocal::calibrate::{
    calibrate_detected_on, detect_frames_on, Backend, Calibration, CalibrationConfig, Progress,
};
use sonocal::geometry::RotationMode;
use sonocal::io::dataset::read_dataset;
use sonocal::report::{self, Table4Row};
use sonocal::solve::FitnessMode;

use super::{bar, cmd_simulate, gpu_backend, write_json, BackendArg, FidelityArg};
use sonocal::io;

/// Creates `out` (its parent exists: checked before) and returns the folder the demo
/// simulates into: `out/dataset` kept, or a temporary one named after `tag`.
pub(super) fn demo_folder(out: &Path, keep_data: bool, tag: &str) -> anyhow::Result<PathBuf> {
    sweep_stale_demos(&std::env::temp_dir());
    if !out.is_dir() {
        std::fs::create_dir(out)
            .with_context(|| format!("{}: cannot create the output folder", out.display()))?;
    }
    Ok(if keep_data {
        out.join("dataset")
    } else {
        std::env::temp_dir().join(format!("{tag}-{}", std::process::id()))
    })
}

/// Removes what demos killed before they could clean up left in `tmp`: their temporary
/// dataset folders (`sonocal-demo-PID`, `sonocal-demo-live-PID`) and a simulation's
/// staging beside them (`.sonocal-demo-PID.tmp-PID`, `….old-PID`), when that process is
/// gone. Another running demo's are left alone.
pub(super) fn sweep_stale_demos(tmp: &Path) {
    let Ok(entries) = std::fs::read_dir(tmp) else {
        return;
    };
    let gone = |pid: &str| {
        pid.parse::<u32>()
            .is_ok_and(|p| p != std::process::id() && !Path::new(&format!("/proc/{p}")).exists())
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let bare = name.strip_prefix('.').unwrap_or(&name);
        let Some(rest) = ["sonocal-demo-live-", "sonocal-demo-"]
            .iter()
            .find_map(|p| bare.strip_prefix(p))
        else {
            continue;
        };
        // `PID`, or `PID.tmp-PID2` / `PID.old-PID2` for a staging folder.
        let (pid, writer) = match rest.split_once('.') {
            Some((pid, tail)) if name.starts_with('.') => {
                match tail
                    .strip_prefix("tmp-")
                    .or_else(|| tail.strip_prefix("old-"))
                {
                    Some(w) => (pid, Some(w)),
                    None => continue,
                }
            }
            None if !name.starts_with('.') => (rest, None),
            _ => continue,
        };
        if gone(pid) && writer.is_none_or(gone) {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// Fails once SIGINT/SIGTERM has arrived (the demos catch them: they stop between
/// steps, remove their temporary data and write nothing).
pub(super) fn not_interrupted() -> anyhow::Result<()> {
    if sonocal::interrupt::interrupted() {
        anyhow::bail!("interrupted: nothing written");
    }
    Ok(())
}

/// The demos' phantom: the default rig, realistic, into `data_dir` (replaced with
/// `force`; a temporary folder of this process is always ours to replace).
pub(super) fn simulate_phantom(
    data_dir: &Path,
    force: bool,
    cycles: u32,
    seed: u64,
) -> anyhow::Result<()> {
    cmd_simulate(
        data_dir,
        force,
        FidelityArg::Realistic,
        cycles,
        seed,
        false,
        &crate::RigArgs::default_rig(),
    )
}

pub(super) fn measured_row(method: &str, cal: &Calibration, protocol: &str) -> Table4Row {
    let e = match protocol {
        "cross-cycle" => cal.evaluation.cross_cycle,
        _ => cal.evaluation.leave_one_phase_out,
    };
    Table4Row {
        method: format!("{method} [{protocol}]"),
        source: "measured: this run, simulated phantom".into(),
        cr_mm: e.map(|e| e.cr_mm),
        tre_mm: e.map(|e| e.tre_mm),
    }
}

pub(super) fn cmd_demo(
    out: &Path,
    force: bool,
    seed: u64,
    cycles: u32,
    keep_data: bool,
    backend_arg: BackendArg,
) -> anyhow::Result<()> {
    let start = Instant::now();
    sonocal::catch_interrupts();
    let backend = gpu_backend(backend_arg)?;
    let data_dir = demo_folder(out, keep_data, "sonocal-demo")?;
    println!("sonocal demo: simulated realistic phantom, {cycles} cycles × 2 sequences × 90 frames, seed {seed}");
    simulate_phantom(&data_dir, force || !keep_data, cycles, seed)?;
    let result = (|| -> anyhow::Result<()> {
        not_interrupted()?;
        let ds = read_dataset(&data_dir)?;
        let base = CalibrationConfig {
            seed,
            ..CalibrationConfig::default()
        };
        let fb = bar(ds.frames.len(), "markers");
        let det_markers =
            detect_frames_on(&ds, &base, Backend::from(backend.as_ref()), &|| fb.inc(1))?;
        fb.finish_and_clear();
        let variants: [(&str, FitnessMode, RotationMode); 4] = [
            (
                "this engine: markers, full fitness, unit rotation (default)",
                FitnessMode::Full,
                RotationMode::Unit,
            ),
            (
                "markers, paper fitness (eq. 12), unit rotation",
                FitnessMode::Paper,
                RotationMode::Unit,
            ),
            (
                "markers, full fitness, paper rotation (eq. 2-3)",
                FitnessMode::Full,
                RotationMode::Paper,
            ),
            (
                "markers, paper fitness, paper rotation",
                FitnessMode::Paper,
                RotationMode::Paper,
            ),
        ];
        let mut rows = report::paper_table4();
        let mut default_cal = None;
        for (name, fitness, rotation) in variants {
            not_interrupted()?;
            let cfg = CalibrationConfig {
                fitness,
                rotation,
                ..base
            };
            let cal = calibrate_detected_on(
                &ds,
                &cfg,
                &det_markers,
                Backend::from(backend.as_ref()),
                &Progress::default(),
            )?;
            rows.push(measured_row(name, &cal, "leave-one-phase-out"));
            rows.push(measured_row(name, &cal, "cross-cycle"));
            if default_cal.is_none() {
                default_cal = Some(cal);
            }
        }
        let paper_cfg = CalibrationConfig {
            seed,
            ..CalibrationConfig::paper()
        };
        not_interrupted()?;
        let fb = bar(ds.frames.len(), "ORB");
        let det_orb = detect_frames_on(&ds, &paper_cfg, Backend::from(backend.as_ref()), &|| {
            fb.inc(1)
        })?;
        fb.finish_and_clear();
        let paper_cal = calibrate_detected_on(
            &ds,
            &paper_cfg,
            &det_orb,
            Backend::from(backend.as_ref()),
            &Progress::default(),
        )?;
        rows.push(measured_row(
            "the paper's method: ORB, paper fitness, paper rotation",
            &paper_cal,
            "leave-one-phase-out",
        ));
        rows.push(measured_row(
            "the paper's method: ORB, paper fitness, paper rotation",
            &paper_cal,
            "cross-cycle",
        ));

        let cal = default_cal.context("no calibration ran")?;
        println!();
        print!("{}", report::summary(&cal));
        print!("{}", report::verdict_lines(&cal.verdict));
        println!();
        print!(
            "{}",
            report::table3(&cal.evaluation.markers, &cal.evaluation.leave_one_phase_out)
        );
        println!("(The paper's own Table 3 cannot be re-run: its physical positions are not its Table 1 markers, erratum E6, docs/model.md.)\n");
        print!("{}", report::table4(&rows));
        println!("\nThe paper's method on the same frames:");
        print!("{}", report::summary(&paper_cal));

        not_interrupted()?;
        let json_path = out.join("result.json");
        let mut value = report::result_json(&ds, &cal);
        value["demo"] = json!({
            "simulation": { "fidelity": "realistic", "cycles": cycles, "seed": seed },
            "table4": rows.iter().map(|r| json!({"method": r.method, "source": r.source, "cr_mm": r.cr_mm, "tre_mm": r.tre_mm})).collect::<Vec<_>>(),
        });
        write_json(&json_path, &value)?;
        write_json(
            &out.join("result_paper_method.json"),
            &report::result_json(&ds, &paper_cal),
        )?;
        let fig = out.join("theta.png");
        io::write_atomic(&fig, &report::theta_figure(&ds, &cal).png()?)?;
        println!(
            "\nwrote {}, {}, {}",
            json_path.display(),
            out.join("result_paper_method.json").display(),
            fig.display()
        );
        Ok(())
    })();
    if !keep_data {
        let _ = std::fs::remove_dir_all(&data_dir);
    }
    result?;
    println!("demo finished in {:.1} s", start.elapsed().as_secs_f64());
    Ok(())
}
