//! The detector and the calibration over the simulator's family of rigs (issue #10).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use sonocal::calibrate::{calibrate, CalibrationConfig, Progress};
use sonocal::sim::{simulate, Fidelity, Scenario, SimConfig};

#[derive(Debug, Default, Clone, Copy)]
struct DetStats {
    truth: usize,
    recalled: usize,
    /// Mean of v − truth over markers found within 10 px.
    bias_v: f64,
    bias_u: f64,
    rms: f64,
    near: usize,
    /// Largest axial and lateral error among markers within 10 px, and how many are off
    /// by more than 1 px.
    worst_v: f64,
    worst_u: f64,
    over_1px: usize,
}

fn detection_stats(ds: &sonocal::Dataset, cal: &sonocal::calibrate::Calibration) -> DetStats {
    let truth = ds.truth.as_ref().expect("truth");
    let mut s = DetStats::default();
    let (mut sv, mut su, mut sq) = (0.0, 0.0, 0.0);
    for f in &cal.frames {
        let tm = truth.markers(f.sequence, f.frame).expect("truth");
        for (i, t) in tm.iter().enumerate() {
            s.truth += 1;
            if let Some(Some(m)) = f.markers.get(i) {
                let (du, dv) = (m[0] - t[0], m[1] - t[1]);
                let d = (du * du + dv * dv).sqrt();
                if d <= 3.0 {
                    s.recalled += 1;
                }
                if d <= 10.0 {
                    if std::env::var("FAMILY_HIST").is_ok() {
                        eprintln!("ERR {} {} {i} {du:.3} {dv:.3}", f.sequence, f.frame);
                    }
                    s.near += 1;
                    s.worst_v = s.worst_v.max(dv.abs());
                    s.worst_u = s.worst_u.max(du.abs());
                    s.over_1px += (d > 1.0) as usize;
                    sv += dv;
                    su += du;
                    sq += d * d;
                }
            }
        }
    }
    let n = s.near.max(1) as f64;
    s.bias_v = sv / n;
    s.bias_u = su / n;
    s.rms = (sq / n).sqrt();
    s
}

/// A scan over named scenarios and random members, printed (run with --nocapture).
#[test]
#[ignore]
fn scan_family() {
    let n: u64 = std::env::var("FAMILY_N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(8);
    let first: u64 = std::env::var("FAMILY_FIRST")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1000);
    let mut configs: Vec<(String, SimConfig)> = Vec::new();
    if std::env::var("FAMILY_NAMED").is_ok() {
        for s in Scenario::ALL {
            if s != Scenario::Random {
                configs.push((s.name().into(), s.config(Fidelity::Realistic, 2, 1)));
            }
        }
    }
    let only: Vec<u64> = std::env::var("FAMILY_ONLY")
        .ok()
        .map(|v| v.split(',').filter_map(|x| x.parse().ok()).collect())
        .unwrap_or_default();
    for seed in first..first + n {
        if !only.is_empty() && !only.contains(&seed) {
            continue;
        }
        configs.push((
            format!("random {seed}"),
            Scenario::Random.config(Fidelity::Realistic, 2, seed),
        ));
    }
    for (name, cfg) in configs {
        let ds = simulate(&cfg, &|| {});
        let cal = calibrate(&ds, &CalibrationConfig::default(), &Progress::default()).expect("cal");
        let d = detection_stats(&ds, &cal);
        if let Some(e) = &cal.estimated {
            let show =
                |p: &sonocal::estimate::ParamEstimate, scale: f64| match (p.value, p.half_width) {
                    (Some(v), Some(h)) => format!("{:+.4}±{:.4}", v * scale, h * scale),
                    _ => format!(
                        "n/i (fit {:+.4} ±{:.4}: {})",
                        p.fitted.unwrap_or(f64::NAN) * scale,
                        p.half_width.unwrap_or(f64::NAN) * scale,
                        p.reason
                            .as_deref()
                            .unwrap_or("")
                            .chars()
                            .take(60)
                            .collect::<String>()
                    ),
                };
            eprintln!(
                "{name:>12}: offset {} (truth {:+.4}) mm, lag {} (truth {:+.2}) ms, {} iterations, rms {:.4} → {:.4}",
                show(&e.offset_mm, 1.0),
                cfg.echo_truth().offset_mm,
                show(&e.lag_s, 1e3),
                cfg.lag_s * 1e3,
                e.iterations,
                e.rms_before_mm,
                e.rms_after_mm
            );
        }
        let t = cal.truth.as_ref().expect("truth");
        if let Some(u) = &cal.uncertainty {
            let sig: Vec<f64> = u
                .phases
                .iter()
                .flatten()
                .map(|p| p.rotation_sigma_deg)
                .collect();
            let med = sonocal::eval::median(&sig).unwrap_or(f64::NAN);
            eprintln!(
                "{name:>12}: coverage {:.3}, σ median {med:.4}°, noise {}; warnings {:?}",
                t.rotation_ci95_coverage.unwrap_or(f64::NAN),
                u.noise
                    .iter()
                    .map(|c| format!("{} {:.3}", c.name, c.sigma_mm))
                    .collect::<Vec<_>>()
                    .join(", "),
                cal.warnings
            );
        }
        let echo = cfg.echo_truth();
        let rv = cfg.meta.image.mm_per_px[1];
        eprintln!(
            "{name:>12}: recall {:.4} near {:.4} bias v {:+.3} px (offset truth {:+.3} px) u {:+.3} rms {:.3} worst v {:.2} u {:.2} >1px {} | rot {:.3}° cross TRE {:.3} | {} r={:.2}/{:.2} lag {:.0} ms sweep {:.1}",
            d.recalled as f64 / d.truth as f64,
            d.near as f64 / d.truth as f64,
            d.bias_v,
            -echo.offset_mm / rv,
            d.bias_u,
            d.rms,
            d.worst_v,
            d.worst_u,
            d.over_1px,
            t.rotation_error_deg_median.unwrap_or(f64::NAN),
            cal.evaluation.cross_cycle.map_or(f64::NAN, |c| c.tre_mm),
            cfg.ultrasound.echo.describe(),
            echo.ball_radius_mm,
            cfg.meta.ball_radius_mm,
            cfg.lag_s * 1e3,
            cfg.motion.sweep_mm,
        );
    }
}

/// Prints column profiles through the first frame's balls of a random member.
#[test]
#[ignore]
fn dump_profiles() {
    let seed: u64 = std::env::var("FAMILY_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1007);
    let cfg = if let Ok(name) = std::env::var("FAMILY_SCENARIO") {
        Scenario::parse(&name)
            .expect("scenario")
            .config(Fidelity::Realistic, 1, seed)
    } else {
        Scenario::Random.config(Fidelity::Realistic, 1, seed)
    };
    let ds = simulate(&cfg, &|| {});
    let truth = ds.truth.as_ref().unwrap();
    // The first frame with a ball not detected within 3 px (or frame 10).
    let p0 = sonocal::detect::markers::MarkerParams::of(&ds.meta, 4);
    let fi = ds
        .frames
        .iter()
        .position(|f| {
            let img = sonocal::io::dataset::load_frame(&ds, f).unwrap();
            let dets = sonocal::detect::markers::detect_markers(img.as_ref(), &p0);
            truth
                .markers(f.sequence, f.frame)
                .unwrap()
                .iter()
                .any(|t| !dets.iter().any(|d| (d.u - t[0]).hypot(d.v - t[1]) < 3.0))
        })
        .unwrap_or(10);
    let fi = std::env::var("FAMILY_FRAME")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(fi);
    eprintln!("frame index {fi}");
    let f = &ds.frames[fi];
    let img = sonocal::io::dataset::load_frame(&ds, f).unwrap();
    let rv = cfg.meta.ball_radius_mm / cfg.meta.image.mm_per_px[1];
    for t in truth.markers(f.sequence, f.frame).unwrap() {
        let (u, v) = (t[0].round() as i64, t[1]);
        let top = (v - rv - 12.0) as i64;
        let prof: Vec<String> = (top..top + 45)
            .map(|y| format!("{}", img.data[(y as usize) * img.width + u as usize]))
            .collect();
        eprintln!(
            "u {u} v {v:.2} echo at {:.2} (rows from {top}): {}",
            v - rv,
            prof.join(" ")
        );
    }
    let p = sonocal::detect::markers::MarkerParams::of(&ds.meta, 4);
    {
        use sonocal::detect::markers::*;
        let b = StreakBoxes::of(&p);
        let resp = streak_response(img.as_ref(), &b);
        let den = b.denominator();
        let thr = threshold_from_histogram(&response_histogram(&resp, den), p.min_contrast);
        let w = img.width;
        let mut sorted: Vec<i64> = resp.iter().map(|r| r / den).collect();
        sorted.sort();
        let q = |f: f64| sorted[((sorted.len() as f64 - 1.0) * f) as usize];
        eprintln!("boxes {b:?} threshold {thr} grey; quantiles 0.5 {} 0.9 {} 0.99 {} 0.999 {} 0.9999 {} max {}", q(0.5), q(0.9), q(0.99), q(0.999), q(0.9999), q(1.0));
        for t in truth.markers(f.sequence, f.frame).unwrap() {
            let (u, v) = (t[0].round() as i64, (t[1] - rv).round() as i64);
            let mut best = i64::MIN;
            for yy in v - 6..v + 3 {
                for xx in u - 2..=u + 2 {
                    best = best.max(resp[yy as usize * w + xx as usize] / den);
                }
            }
            eprintln!("ball at {u},{v}: best response {best}");
        }
    }
    let peaks = sonocal::detect::markers::streak_peaks(img.as_ref(), &p, 16);
    eprintln!("peaks {:?}", peaks);
    eprintln!(
        "dets {:?}",
        sonocal::detect::markers::detect_markers(img.as_ref(), &p)
    );
}
