//! Real recordings: `detect` (bright dots per frame, optionally the N-wire patterns and
//! a comparison with PLUS's own segmentation) and `nwire` (N-wire calibration and PRE3D).

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde_json::json;

use sonocal::detect::dots::{detect_dots, DotParams};
use sonocal::io::mha::{self, SequenceReader};
use sonocal::io::plus::{read_config, read_results, PlusConfig};
use sonocal::nwire::{self, agreement, find_patterns};
use sonocal::GrayView;

use sonocal::report;

use super::write_json;

/// One frame to detect in, from either kind of input.
struct Input {
    index: usize,
    label: serde_json::Value,
    timestamp_s: Option<f64>,
    ok: bool,
    image: std::sync::Arc<sonocal::GrayImage>,
}

/// Calls `each` on every frame of a sequence file (streamed) or a dataset folder, with
/// the file's image orientation (a folder has none).
fn for_each_frame(
    input: &Path,
    mut each: impl FnMut(Input, Option<&str>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    if mha::is_sequence_file(input) {
        let mut r = SequenceReader::open(input)?;
        let orientation = r.header().orientation.clone();
        while let Some(f) = r.next_frame() {
            let f = f?;
            let frame = Input {
                index: f.info.index,
                label: json!(f.info.index),
                timestamp_s: f.info.timestamp_s,
                ok: f.info.image_ok,
                image: std::sync::Arc::new(f.image),
            };
            each(frame, orientation.as_deref())?;
        }
        Ok(())
    } else {
        let ds = sonocal::io::dataset::read_dataset(input)?;
        for (i, f) in ds.frames.iter().enumerate() {
            let img = sonocal::io::dataset::load_frame(&ds, f)?;
            let frame = Input {
                index: i,
                label: json!({"sequence": f.sequence, "frame": f.frame}),
                timestamp_s: Some(f.timestamp_s),
                ok: true,
                image: img,
            };
            each(frame, None)?;
        }
        Ok(())
    }
}

pub(super) fn cmd_detect(
    input: &Path,
    json_out: &Path,
    config: Option<&Path>,
    reference: Option<&Path>,
) -> anyhow::Result<()> {
    let cfg: Option<PlusConfig> = config.map(read_config).transpose()?;
    let params = cfg
        .as_ref()
        .map_or_else(DotParams::default, nwire::dot_params);
    let mut frames = Vec::new();
    let mut found: Vec<Vec<[f64; 2]>> = Vec::new();
    let mut first_t: Option<f64> = None;
    let (mut invalid, mut unrecognised) = (Vec::new(), Vec::new());
    for_each_frame(input, |f, orientation| {
        first_t = first_t.or(f.timestamp_s);
        if !f.ok {
            invalid.push(f.index);
            frames.push(json!({"index": f.index, "frame": f.label, "timestamp_s": f.timestamp_s, "status": "invalid"}));
            found.push(Vec::new());
            return Ok(());
        }
        let dots = detect_dots(GrayView::from(f.image.as_ref()), &params);
        let dots_json: Vec<_> = dots
            .iter()
            .map(|d| json!({"u": d.u, "v": d.v, "score": d.score, "area": d.area}))
            .collect();
        let mut entry = json!({"index": f.index, "frame": f.label, "timestamp_s": f.timestamp_s, "status": "ok", "dots": dots_json});
        match &cfg {
            Some(c) => match find_patterns(&dots, c, orientation) {
                Some(w) => {
                    entry["wires"] = json!(w
                        .iter()
                        .map(|d| json!({"wire": c.patterns[d.pattern][d.wire].name, "pattern": d.pattern + 1, "u": d.u, "v": d.v}))
                        .collect::<Vec<_>>());
                    found.push(w.iter().map(|d| [d.u, d.v]).collect());
                }
                None => {
                    entry["status"] = json!("unrecognised");
                    unrecognised.push(f.index);
                    found.push(Vec::new());
                }
            },
            None => found.push(dots.iter().map(|d| [d.u, d.v]).collect()),
        }
        frames.push(entry);
        Ok(())
    })?;
    let mut out = json!({
        "format": "sonocal-detect/1",
        "input": input.display().to_string(),
        "detector": {
            "opening_radius_px": params.opening_radius_px,
            "threshold_fraction": params.threshold_fraction,
            "clip": params.clip.map(|(o, s)| json!({"origin": o, "size": s})),
            "patterns": cfg.is_some(),
        },
        "frames": frames,
        "invalid_frames": invalid,
        "unrecognised_frames": unrecognised,
    });
    println!(
        "{}: {} frames, {} dots{}; {} invalid (skipped), {} without the N patterns",
        input.display(),
        found.len(),
        found.iter().map(Vec::len).sum::<usize>(),
        if cfg.is_some() {
            " on the N-wire patterns"
        } else {
            ""
        },
        invalid.len(),
        unrecognised.len()
    );
    if cfg.is_none() && !mha::is_sequence_file(input) {
        println!(
            "note: detect finds PLUS-style dots (N-wire cross-sections: opening radius {:.1} px, threshold {:.0} % of the brightest), not a ball's echo; `calibrate` finds the balls with its marker detector",
            params.opening_radius_px,
            100.0 * params.threshold_fraction
        );
    }
    if let Some(r) = reference {
        let res = read_results(r)?;
        let t0 = first_t
            .context("the input's first frame has no timestamp to match PLUS's results by")?;
        let (section, seg) = res.section_at(t0).with_context(|| {
            format!("{}: neither its calibration nor its validation data starts at t = {t0} s, the input's first frame", r.display())
        })?;
        let refs: Vec<Vec<[f64; 2]>> = (0..found.len())
            .map(|i| {
                seg.get(&i)
                    .map(|f| f.points.iter().map(|p| p.1).collect())
                    .unwrap_or_default()
            })
            .collect();
        let a = agreement(&found, &refs, 1.5);
        println!(
            "against PLUS's {section} segmentation ({}): {}/{} points found within 1.5 px ({:.2} %), {} extra detections ({:.2} %), median offset {:.4} px, largest {:.3} px",
            r.display(), a.found, a.reference_points, 100.0 * a.found_fraction, a.extra, 100.0 * a.extra_fraction, a.median_offset_px, a.max_offset_px
        );
        out["reference"] = json!({"file": r.display().to_string(), "section": section, "gate_px": 1.5, "agreement": a});
    }
    write_json(json_out, &out)?;
    println!("→ {}", json_out.display());
    Ok(())
}

fn rows(m: &nalgebra::Matrix4<f64>) -> Vec<f64> {
    (0..4)
        .flat_map(|r| (0..4).map(move |c| m[(r, c)]))
        .collect()
}

pub(super) fn cmd_nwire(
    config: &Path,
    calibration: &Path,
    validation: &Path,
    json_out: &Path,
    baseline: Option<&Path>,
    itk: Option<&Path>,
) -> anyhow::Result<()> {
    let cfg = read_config(config)?;
    let cal = nwire::observe(calibration, &cfg)?;
    let val = nwire::observe(validation, &cfg)?;
    let fit = nwire::calibrate(&cal.observations).with_context(|| {
        format!(
            "{}: too few middle-wire points ({}) for a calibration",
            calibration.display(),
            cal.observations.len()
        )
    })?;
    let m = fit.image_to_probe;
    let pv = nwire::pre3d(&m, &val.observations);
    let pc = nwire::pre3d(&m, &cal.observations);
    let frames = |r: &nwire::Recording| {
        json!({"total": r.frames, "invalid": r.invalid, "unrecognised": r.unrecognised,
               "middle_wire_points": r.observations.len()})
    };
    let mut out = json!({
        "format": "sonocal-nwire/1",
        "config": config.display().to_string(),
        "calibration": calibration.display().to_string(),
        "validation": validation.display().to_string(),
        "image_to_probe": rows(&m),
        "pre3d_validation_mm": pv,
        "pre3d_calibration_mm": pc,
        "fit": {"points": cal.observations.len(), "used": fit.used, "outliers": fit.outliers, "iterations": fit.iterations},
        "frames": {"calibration": frames(&cal), "validation": frames(&val)},
    });
    println!("N-wire calibration: {} middle-wire points from {} frames ({} invalid, {} without the Ns), {} used, {} outliers",
        cal.observations.len(), cal.frames, cal.invalid.len(), cal.unrecognised.len(), fit.used, fit.outliers);
    println!("image → probe (mm per px, mm):");
    for r in 0..4 {
        println!(
            "  {:>11.6} {:>11.6} {:>11.6} {:>11.4}",
            m[(r, 0)],
            m[(r, 1)],
            m[(r, 2)],
            m[(r, 3)]
        );
    }
    println!(
        "PRE3D validation {:.3} ± {:.3} mm ({} frames), calibration {:.3} ± {:.3} mm (lowest 95 %)",
        pv.mean, pv.std, val.frames, pc.mean, pc.std
    );
    if let Some(b) = baseline {
        let res = read_results(b)?;
        let (dt, da) = nwire::difference(&m, &res.image_to_probe);
        let rel = |ours: f64, theirs: Option<f64>| theirs.map(|t| (ours - t) / t);
        println!(
            "against PLUS's result ({}): image → probe {:.3} mm and {:.3}° apart; PLUS's PRE3D validation {}, calibration {}",
            b.display(),
            dt,
            da,
            res.pre3d_validation.map_or("-".into(), |v| format!("{:.3} ± {:.3} mm", v.mean, v.std)),
            res.pre3d_calibration.map_or("-".into(), |v| format!("{:.3} ± {:.3} mm", v.mean, v.std)),
        );
        out["baseline"] = json!({
            "file": b.display().to_string(),
            "image_to_probe": rows(&res.image_to_probe),
            "translation_difference_mm": dt,
            "rotation_difference_deg": da,
            "pre3d_validation_mm": res.pre3d_validation,
            "pre3d_calibration_mm": res.pre3d_calibration,
            "pre3d_validation_relative_difference": rel(pv.mean, res.pre3d_validation.map(|v| v.mean)),
            "pre3d_validation_with_baseline_matrix_mm": nwire::pre3d(&res.image_to_probe, &val.observations),
        });
    }
    write_json(json_out, &out)?;
    println!("→ {}", json_out.display());
    if let Some(p) = itk {
        let text = report::itk_transform(&m).context("image → probe is singular")?;
        sonocal::io::write_atomic(p, text.as_bytes())?;
        println!("→ {} (ITK transform)", p.display());
    }
    Ok(())
}

/// `calibrate --export DIR`: per phase and curve the image → breast transform as an ITK
/// file (`cycleC_phasePP_curveS.tfm`), the θ(t) figure, per-marker errors with bars
/// (mean ± std over the leave-one-phase-out tests), and a frame with its detections.
pub(super) fn export_calibration(
    dir: &Path,
    force: bool,
    ds: &sonocal::Dataset,
    cal: &sonocal::calibrate::Calibration,
) -> anyhow::Result<()> {
    let mut summary = String::new();
    sonocal::io::write_staged(dir, force, export_entry, |staging| {
        summary = export_into(staging, dir, ds, cal)
            .map_err(|e| sonocal::Error::Invalid(format!("{e:#}")))?;
        Ok(())
    })?;
    println!("{summary}");
    Ok(())
}

/// Whether `name` is one an export writes (what `--force` may replace in its folder).
pub(super) fn export_entry(name: &str) -> bool {
    name.ends_with(".tfm") || name.ends_with(".png")
}

/// Writes the export into `staging` (to be renamed `dir`); the line to print.
fn export_into(
    staging: &Path,
    dir: &Path,
    ds: &sonocal::Dataset,
    cal: &sonocal::calibrate::Calibration,
) -> anyhow::Result<String> {
    std::fs::create_dir(staging)
        .with_context(|| format!("{}: cannot create", staging.display()))?;
    let mut n = 0;
    for p in &cal.phases {
        for s in [1u8, 2] {
            let Some(t) = cal.image_to_breast(ds, p, s) else {
                continue;
            };
            let Some(text) = report::itk_transform(&t) else {
                continue;
            };
            let name = format!("cycle{}_phase{:02}_curve{s}.tfm", p.cycle, p.phase);
            std::fs::write(staging.join(&name), text.as_bytes())
                .with_context(|| format!("{}", dir.join(&name).display()))?;
            n += 1;
        }
    }
    let write = |name: &str, bytes: &[u8]| -> anyhow::Result<PathBuf> {
        std::fs::write(staging.join(name), bytes)
            .with_context(|| format!("{}", dir.join(name).display()))?;
        Ok(dir.join(name))
    };
    let theta = write("theta.png", &report::theta_figure(ds, cal).png()?)?;
    let markers = write(
        "marker_errors.png",
        &report::marker_error_figure(cal).png()?,
    )?;
    let mut drawn = None;
    if let Some(i) = cal.frames.iter().position(|f| f.found() == f.markers.len()) {
        let fm = &cal.frames[i];
        if let Some(entry) = ds
            .frames
            .iter()
            .find(|e| e.sequence == fm.sequence && e.frame == fm.frame)
        {
            let img = sonocal::io::dataset::load_frame(ds, entry)?;
            let truth = ds
                .truth
                .as_ref()
                .and_then(|t| t.markers(fm.sequence, fm.frame));
            let name = format!("detections_seq{}_frame{}.png", fm.sequence, fm.frame);
            drawn = Some(write(
                &name,
                &report::detections_figure(&img, fm, truth).png()?,
            )?);
        }
    }
    Ok(format!(
        "exported {n} ITK transforms, {}, {}{} → {}",
        theta.display(),
        markers.display(),
        drawn.map_or(String::new(), |p| format!(", {}", p.display())),
        dir.display()
    ))
}

/// `sonocal compare`.
pub(super) fn cmd_compare(
    plus: Option<&Path>,
    seed: u64,
    json_out: Option<&Path>,
) -> anyhow::Result<()> {
    use sonocal::report::CompareRow;
    let default = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/plus");
    let dir = plus.unwrap_or(&default);
    let file = |n: &str| dir.join(n);
    let (config, cal_seq, val_seq, results) = (
        file("PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml"),
        file("fCal_Test_Calibration_3NWires.igs.mha"),
        file("fCal_Test_Validation_3NWires.igs.mha"),
        file("FreehandCalibration3NWires.results.xml"),
    );
    for f in [&config, &cal_seq, &val_seq, &results] {
        anyhow::ensure!(
            f.exists(),
            "{}: missing (give the PLUS folder with --plus)",
            f.display()
        );
    }
    println!("sonocal compare: the dynamic method on the simulated phantom (seed {seed}), N-wire on the PLUS recordings in {}", dir.display());
    let ds = sonocal::sim::simulate(
        &sonocal::sim::SimConfig::new(sonocal::sim::Fidelity::Realistic, 2, seed),
        &|| {},
    );
    let cfg = sonocal::calibrate::CalibrationConfig {
        seed,
        ..Default::default()
    };
    let cal = sonocal::calibrate::calibrate(&ds, &cfg, &Default::default())?;
    let pcfg = read_config(&config)?;
    let c_obs = nwire::observe(&cal_seq, &pcfg)?;
    let v_obs = nwire::observe(&val_seq, &pcfg)?;
    let fit = nwire::calibrate(&c_obs.observations).context("too few middle-wire points")?;
    let plus_res = read_results(&results)?;
    let row =
        |method: &str, metric: &str, v: Option<f64>, sd: Option<f64>, source: &str| CompareRow {
            method: method.into(),
            metric: metric.into(),
            value_mm: v,
            std_mm: sd,
            source: source.into(),
        };
    let sim = format!("measured: this run, simulated phantom, 2 cycles, seed {seed}");
    let real = "measured: this run, PLUS recordings (820×616, 188 + 94 frames)";
    // The paper's quoted figures, one row per measure.
    let mut rows: Vec<CompareRow> = report::paper_table4()
        .into_iter()
        .flat_map(|q| {
            [("CR", q.cr_mm), ("TRE", q.tre_mm)].map(|(k, v)| row(&q.method, k, v, None, &q.source))
        })
        .collect();
    let me = "dynamic method, this engine (markers, full, unit)";
    for (protocol, e) in [
        ("leave-one-phase-out", cal.evaluation.leave_one_phase_out),
        ("cross-cycle", cal.evaluation.cross_cycle),
    ] {
        rows.push(row(
            me,
            &format!("CR, {protocol}"),
            e.map(|e| e.cr_mm),
            None,
            &sim,
        ));
        rows.push(row(
            me,
            &format!("TRE, {protocol}"),
            e.map(|e| e.tre_mm),
            None,
            &sim,
        ));
    }
    let nw = "N-wire, this engine";
    for (set, obs) in [("validation", &v_obs), ("calibration", &c_obs)] {
        let p = nwire::pre3d(&fit.image_to_probe, &obs.observations);
        rows.push(row(
            nw,
            &format!("PRE3D, {set}"),
            Some(p.mean),
            Some(p.std),
            real,
        ));
    }
    let theirs = "quoted: PLUS's results file for the same recordings";
    for (set, v) in [
        ("validation", plus_res.pre3d_validation),
        ("calibration", plus_res.pre3d_calibration),
    ] {
        rows.push(row(
            "N-wire, PLUS fCal",
            &format!("PRE3D, {set}"),
            v.map(|v| v.mean),
            v.map(|v| v.std),
            theirs,
        ));
    }
    println!();
    print!("{}", report::compare_table(&rows));
    println!(
        "
CR/TRE (README, protocols) and PRE3D (reprojection of the N-wire middle points) are different measures;"
    );
    println!("the paper quotes N-wire CR/TRE from Carbajal et al., the PRE3D rows are measured on real recordings.");
    if let Some(p) = json_out {
        write_json(p, &json!({"format": "sonocal-compare/1", "rows": rows}))?;
        println!("→ {}", p.display());
    }
    Ok(())
}

/// `dataset.json` (or its folder) read as geometry, with its warnings (unknown keys).
pub(super) fn read_meta(path: &Path) -> anyhow::Result<(sonocal::DatasetMeta, Vec<String>)> {
    let file = if path.is_dir() {
        path.join("dataset.json")
    } else {
        path.to_path_buf()
    };
    let text = sonocal::io::read_text(&file, sonocal::io::limits::DATASET_JSON, "a dataset.json")?;
    Ok(sonocal::io::dataset::parse_meta_warned(&file, &text)?)
}

/// `dataset.json` read as geometry, its warnings said on stderr (for the live commands,
/// whose result has no warnings list).
pub(super) fn read_meta_said(path: &Path) -> anyhow::Result<sonocal::DatasetMeta> {
    let (meta, warnings) = read_meta(path)?;
    for w in &warnings {
        eprintln!("warning: {w}");
    }
    Ok(meta)
}

/// `--meta`'s geometry when given, with its warnings (none without it).
fn read_meta_opt(
    meta: Option<&Path>,
) -> anyhow::Result<(Option<sonocal::DatasetMeta>, Vec<String>)> {
    Ok(match meta.map(read_meta).transpose()? {
        Some((m, w)) => (Some(m), w),
        None => (None, Vec::new()),
    })
}

/// A dataset folder or a sequence file (with `--meta`'s geometry), the geometry's warnings
/// first among the dataset's.
pub(super) fn read_input(input: &Path, meta: Option<&Path>) -> anyhow::Result<sonocal::Dataset> {
    let (meta, mut warnings) = read_meta_opt(meta)?;
    let mut ds = sonocal::io::convert::read_any(input, meta)?;
    warnings.append(&mut ds.warnings);
    ds.warnings = warnings;
    Ok(ds)
}

pub(super) fn cmd_convert(
    input: &Path,
    output: &Path,
    meta: Option<&Path>,
    compressed: bool,
    force: bool,
) -> anyhow::Result<()> {
    use sonocal::io::convert;
    match (mha::is_sequence_file(input), mha::is_sequence_file(output)) {
        (true, false) => {
            let (meta, meta_warnings) = read_meta_opt(meta)?;
            let ds = convert::sequence_to_folder(input, meta, output, force)?;
            for w in meta_warnings.iter().chain(&ds.warnings) {
                eprintln!("warning: {w}");
            }
            println!(
                "{} → {}: {} frames ({} in sequence 1, {} in sequence 2)",
                input.display(),
                output.display(),
                ds.frames.len(),
                ds.frames.iter().filter(|f| f.sequence == 1).count(),
                ds.frames.iter().filter(|f| f.sequence == 2).count()
            );
        }
        (false, true) => {
            anyhow::ensure!(meta.is_none(), "--meta is for reading sequence files");
            let ds = sonocal::io::dataset::read_dataset(input)?;
            let n = convert::write_sequence(&ds, output, compressed, &|| {})?;
            println!("{} → {}: {n} frames", input.display(), output.display());
        }
        (true, true) => anyhow::bail!(
            "both are sequence files: convert goes between a sequence file and a dataset folder"
        ),
        (false, false) => {
            anyhow::ensure!(
                meta.is_none(),
                "a dataset folder has its own dataset.json: --meta is for sequence files"
            );
            let ds = sonocal::io::dataset::read_dataset(input)?;
            anyhow::ensure!(
                ds.meta.recordings.is_some(),
                "one of the two must be a sequence file (.mha, .igs.mha or .mhd), or the input a folder whose dataset.json names its recordings (written out as frames.csv, poses.csv and PNGs)"
            );
            for w in &ds.warnings {
                eprintln!("warning: {w}");
            }
            sonocal::io::dataset::write_dataset(output, force, &ds, &|| {})?;
            println!(
                "{} → {}: {} frames ({} in sequence 1, {} in sequence 2), {} tracker samples",
                input.display(),
                output.display(),
                ds.frames.len(),
                ds.frames.iter().filter(|f| f.sequence == 1).count(),
                ds.frames.iter().filter(|f| f.sequence == 2).count(),
                ds.poses[0].len() + ds.poses[1].len()
            );
        }
    }
    Ok(())
}
