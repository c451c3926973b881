//! The whole CPU path on the simulated phantom, against its known truth.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use sonocal::calibrate::{calibrate, solve_phases, CalibrationConfig, Progress};

use common::truth_pixel_frames;
use sonocal::geometry::{breast_rotation, rotation_angle_between, RotationMode};
use sonocal::report::result_json;
use sonocal::sim::{simulate, Fidelity, SimConfig};
use sonocal::solve::FitnessMode;

/// Issue #2's accuracy bar on `realistic` data with the default settings, 5 seeds.
#[test]
fn realistic_accuracy_over_five_seeds() {
    for seed in 1..=5u64 {
        let ds = simulate(&SimConfig::new(Fidelity::Realistic, 2, seed), &|| {});
        let cal = calibrate(
            &ds,
            &CalibrationConfig {
                seed,
                ..CalibrationConfig::default()
            },
            &Progress::default(),
        )
        .expect("calibration");
        let t = cal.truth.as_ref().expect("truth");
        let cross = cal.evaluation.cross_cycle.expect("two cycles");
        let lopo = cal.evaluation.leave_one_phase_out.expect("lopo");
        let det = t.detection_error_px_rms.expect("detections");
        let rot = t.rotation_error_deg_median.expect("rotations");
        // The same phases solved from the truth pixels: what the tracker noise alone
        // leaves, the floor no detector can beat.
        let floor = truth_pixel_rotation_median(&ds, seed);
        eprintln!(
            "seed {seed}: recall {:.4} det {det:.3} px, rot median {rot:.4}° (truth-pixel floor {floor:.4}°), LOPO CR {:.3} TRE {:.3}, cross CR {:.3} TRE {:.3}",
            t.recall, lopo.cr_mm, lopo.tre_mm, cross.cr_mm, cross.tre_mm
        );
        assert!(
            rot <= floor + 0.01,
            "seed {seed}: detection adds {}° to the median rotation error",
            rot - floor
        );
        assert_eq!(t.recall, 1.0, "seed {seed}: recall");
        assert!(det <= 0.3, "seed {seed}: detection error {det} px");
        assert!(rot <= 0.3, "seed {seed}: median rotation error {rot}°");
        assert!(
            cross.tre_mm <= 0.5,
            "seed {seed}: cross-cycle TRE {}",
            cross.tre_mm
        );
        assert!(
            cross.cr_mm <= 0.45,
            "seed {seed}: cross-cycle CR {}",
            cross.cr_mm
        );
        assert!(
            cal.phases.iter().all(|p| p.solution.is_some()),
            "seed {seed}: unsolved phase"
        );
    }
}

/// The median rotation error (degrees) of the phases solved from the truth pixels.
fn truth_pixel_rotation_median(ds: &sonocal::Dataset, seed: u64) -> f64 {
    truth_pixel_calibration(ds, seed).0
}

/// What the truth pixels give on `ds`: the rotation error median (°) against the truth
/// (a phase's own, or its frames' mean with irregular breaths) and the cross-cycle TRE (mm).
fn truth_pixel_calibration(ds: &sonocal::Dataset, seed: u64) -> (f64, Option<f64>) {
    let truth = ds.truth.as_ref().expect("truth");
    let cfg = CalibrationConfig {
        seed,
        ..CalibrationConfig::default()
    };
    let frames = truth_pixel_frames(ds);
    let phases = solve_phases(ds, &frames, &cfg, &|| {});
    let mut e: Vec<f64> = phases
        .iter()
        .map(|p| {
            let s = p.solution.as_ref().expect("solved");
            let (_, _, rv) = sonocal::geometry::describe_rotation(cfg.rotation, &s.params);
            let t = sonocal::calibrate::truth_rotation(truth, &frames, p).expect("truth rotation");
            rotation_angle_between(
                &breast_rotation(RotationMode::Unit, &rv),
                &breast_rotation(RotationMode::Unit, &t),
            )
            .to_degrees()
        })
        .collect();
    e.sort_by(f64::total_cmp);
    let n = e.len();
    let eval = sonocal::calibrate::evaluate(ds, &frames, &phases, cfg.rotation);
    (
        (e[(n - 1) / 2] + e[n / 2]) / 2.0,
        eval.cross_cycle.map(|c| c.tre_mm),
    )
}

/// On `ideal` data, from the truth pixel positions, every phase's rotation is recovered
/// within 1e-6 rad with the default settings (full fitness, unit rotation). (The paper's
/// rotation, eq. 2–3 not normalised, is not held to this: for small θ the fitness depends
/// on `|axis|` only at second order, a nearly flat valley — erratum E3; the README
/// reports what it reaches.)
#[test]
fn ideal_truth_pixels_recover_rotation_within_1e6_rad() {
    let ds = simulate(&SimConfig::new(Fidelity::Ideal, 1, 11), &|| {});
    let truth = ds.truth.as_ref().expect("truth");
    let frames = truth_pixel_frames(&ds);
    {
        let (rotation, bound) = (RotationMode::Unit, 1e-6);
        let cfg = CalibrationConfig {
            rotation,
            ..CalibrationConfig::default()
        };
        let phases = solve_phases(&ds, &frames, &cfg, &|| {});
        assert_eq!(phases.len(), 90);
        let mut worst = 0.0f64;
        for p in &phases {
            let s = p.solution.as_ref().expect("solved");
            let (_, _, rv) = sonocal::geometry::describe_rotation(rotation, &s.params);
            let solved = breast_rotation(RotationMode::Unit, &rv);
            let t = breast_rotation(
                RotationMode::Unit,
                &truth.rotation(p.cycle, p.phase).expect("truth rotation"),
            );
            worst = worst.max(rotation_angle_between(&solved, &t));
        }
        eprintln!("{rotation:?}: worst rotation error {worst:e} rad");
        assert!(
            worst <= bound,
            "{rotation:?}: worst phase off by {worst} rad"
        );
    }
}

/// A finding, not a target: eq. 12 constrains only each marker's out-of-plane
/// coordinate, so over the whole sphere of rotations it has more than one exact zero.
/// On ideal data from truth pixels, the paper fitness with the unit rotation lands on
/// a rotation far from the truth with (near) zero fitness in some phases.
#[test]
fn paper_fitness_has_exact_zeros_away_from_the_truth() {
    let ds = simulate(&SimConfig::new(Fidelity::Ideal, 1, 11), &|| {});
    let truth = ds.truth.as_ref().expect("truth");
    let frames = truth_pixel_frames(&ds);
    let cfg = CalibrationConfig {
        fitness: FitnessMode::Paper,
        ..CalibrationConfig::default()
    };
    let phases = solve_phases(&ds, &frames, &cfg, &|| {});
    let far: Vec<(f64, f64)> = phases
        .iter()
        .filter_map(|p| {
            let s = p.solution.as_ref()?;
            let t = breast_rotation(RotationMode::Unit, &truth.rotation(p.cycle, p.phase)?);
            let e = rotation_angle_between(&breast_rotation(RotationMode::Unit, &s.params), &t);
            (e > 0.1).then_some((e, s.fitness))
        })
        .collect();
    eprintln!(
        "{} of {} phases far from the truth: {far:?}",
        far.len(),
        phases.len()
    );
    assert!(!far.is_empty(), "no phase found another zero");
    assert!(
        far.iter().all(|&(_, f)| f < 1e-9),
        "a far phase is a local minimum, not a zero: {far:?}"
    );
}

/// The same seed gives the same result, run after run; the swarm's random numbers
/// depend on the seed.
#[test]
fn same_seed_same_result() {
    let ds = simulate(&SimConfig::new(Fidelity::Realistic, 1, 3), &|| {});
    let cfg = CalibrationConfig {
        refine: false,
        ..CalibrationConfig::default()
    };
    let a = calibrate(&ds, &cfg, &Progress::default()).expect("a");
    let b = calibrate(&ds, &cfg, &Progress::default()).expect("b");
    let c = calibrate(
        &ds,
        &CalibrationConfig { seed: 99, ..cfg },
        &Progress::default(),
    )
    .expect("c");
    let params = |x: &sonocal::calibrate::Calibration| -> Vec<Vec<f64>> {
        x.phases
            .iter()
            .map(|p| {
                p.solution
                    .as_ref()
                    .map(|s| s.params.clone())
                    .unwrap_or_default()
            })
            .collect()
    };
    assert_eq!(params(&a), params(&b));
    assert_ne!(params(&a), params(&c));
    assert_eq!(result_json(&ds, &a), result_json(&ds, &b));
}

/// The simulator's contract with its truth: the image-plane truth pixels, mapped
/// through the chain at the truth rotation, land on the known markers (ideal data).
/// A rig as labs have it: the probe's tracked body mounted at an angle to the image (a
/// probe calibration's ImageToProbe, non-square pixels), the bracket located by a tracked
/// reference body with its own axes, and a measured lag given in dataset.json.
fn angled_rig(mut cfg: SimConfig, lag_s: f64) -> SimConfig {
    // The real rig's geometry, with regular breaths phased by index and the given lag.
    let breaths = cfg.motion.clone();
    sonocal::sim::family::real_rig(&mut cfg);
    cfg.motion = breaths;
    cfg.meta.breathing = sonocal::recording::PhaseRule::Index;
    cfg.meta.probe_transform = sonocal::recording::DEFAULT_PROBE_TRANSFORM.into();
    cfg.meta.tracker_lag_s = lag_s;
    cfg.lag_s = lag_s;
    cfg
}

/// Every marker the simulator placed maps back to its breast-frame position through the
/// chain, to the nanometre: on the paper's rig (eq. 4 and 6), and on an angled one
/// (ImageToProbe matrix, tracked bracket, a given lag).
#[test]
fn simulated_chain_is_consistent_with_truth() {
    for (name, cfg) in [
        ("paper", SimConfig::new(Fidelity::Ideal, 1, 5)),
        (
            "angled",
            angled_rig(SimConfig::new(Fidelity::Ideal, 1, 5), 0.065),
        ),
    ] {
        let ds = simulate(&cfg, &|| {});
        let truth = ds.truth.as_ref().expect("truth");
        let g = &ds.meta.image;
        let t0 = nalgebra::Vector3::from(ds.meta.bracket_to_breast_translation_mm);
        let mut worst = 0.0f64;
        for f in &ds.frames {
            let pose = ds.frame_pose(f).expect("pose");
            let itb = sonocal::geometry::image_to_bracket(g, &pose, &ds.meta.bracket);
            let r = breast_rotation(
                RotationMode::Unit,
                &truth.rotation(0, f.frame).expect("rotation"),
            );
            for (i, px) in truth
                .markers(f.sequence, f.frame)
                .expect("pixels")
                .iter()
                .enumerate()
            {
                let q = sonocal::geometry::bracket_point(&itb, g, px[0], px[1]);
                let p = r * q + t0;
                let want = nalgebra::Vector3::from(ds.meta.markers(f.sequence)[i]);
                worst = worst.max((p - want).norm());
            }
        }
        // Frame times sit on the nanosecond grid (dataset::whole_ns) while the breathing
        // truth is per nominal phase: up to 0.5 ns of motion, ~1.5e-9 mm here.
        assert!(worst < 1e-8, "{name}: worst marker misplaced by {worst} mm");
    }
}

/// The angled rig of [`angled_rig`] calibrates as the paper's does: every ball found, the
/// rotations within 0.01° of what the truth pixels give.
#[test]
fn an_angled_rig_calibrates_as_well_as_the_papers() {
    let seed = 3;
    let ds = simulate(
        &angled_rig(SimConfig::new(Fidelity::Realistic, 2, seed), 0.065),
        &|| {},
    );
    let cal = calibrate(
        &ds,
        &CalibrationConfig {
            seed,
            ..CalibrationConfig::default()
        },
        &Progress::default(),
    )
    .expect("calibration");
    let t = cal.truth.as_ref().expect("truth");
    let rot = t.rotation_error_deg_median.expect("rotations");
    let floor = truth_pixel_rotation_median(&ds, seed);
    eprintln!(
        "angled rig: recall {}, rotation median {rot:.4}° (truth pixels {floor:.4}°)",
        t.recall
    );
    assert!(t.recall >= 0.99, "recall {}", t.recall);
    assert!(
        rot <= floor + 0.01,
        "rotation median {rot}° against {floor}°"
    );
    assert!(rot <= 0.3, "rotation median {rot}°");
}

/// Issue #22's real rig, end to end: an angled probe body (ImageToProbe), a bracket with its
/// own axes, poses `ProbeToReference`, irregular breaths (75–125 % of the period, 85–115 %
/// of the amplitude) phased by `motion`, a 65 ms lag given in dataset.json — read from two
/// PLUS recordings in place. Every ball found; rotations within 0.01° of what the truth
/// pixels give on the same rig, cross-cycle TRE within 0.06 mm of theirs. The same rig
/// phased by `index` is never a quiet `ok`: the verdict names the breaths.
#[test]
fn a_real_rig_calibrates_end_to_end() {
    use sonocal::calibrate::verdict::Status;
    use sonocal::recording::PhaseRule;
    let seed = 3;
    let cfg = sonocal::sim::Scenario::RealRig.config(Fidelity::Realistic, 3, seed);
    let sim = simulate(&cfg, &|| {});
    let d = common::scratch("real-rig");
    let folder = d.join("rig");
    sonocal::io::recordings::write_plus_dataset(&folder, false, &sim, true).expect("plus");
    let mut ds = sonocal::io::dataset::read_dataset(&folder).expect("read the recordings");
    assert!(ds.meta.recordings.is_some());
    assert_eq!(ds.meta.probe_transform, "ProbeToReference");
    assert_eq!(ds.meta.breathing, PhaseRule::Motion);
    assert_eq!(ds.meta.tracker_lag_s, 0.065);
    assert_eq!(ds.frames.len(), sim.frames.len());
    let config = CalibrationConfig {
        seed,
        ..CalibrationConfig::default()
    };
    let cal = calibrate(&ds, &config, &Progress::default()).expect("calibration");
    let t = cal.truth.as_ref().expect("truth");
    let rot = t.rotation_error_deg_median.expect("rotations");
    let cross = cal.evaluation.cross_cycle.expect("two breaths").tre_mm;
    let (floor, floor_cross) = truth_pixel_calibration(&ds, seed);
    let floor_cross = floor_cross.expect("two breaths");
    let breaths = [cal.phasing.breaths[0].len(), cal.phasing.breaths[1].len()];
    eprintln!(
        "real rig: {breaths:?} breaths, recall {}, rotation median {rot:.4}° (truth pixels {floor:.4}°), cross-cycle TRE {cross:.4} mm (truth pixels {floor_cross:.4} mm); verdict {:?}",
        t.recall, cal.verdict
    );
    assert!(breaths[0] >= 2 && breaths[1] >= 2, "{breaths:?}");
    assert!(t.recall >= 0.99, "recall {}", t.recall);
    assert!(
        rot <= floor + 0.01,
        "rotation median {rot}° against {floor}°"
    );
    assert!(
        (cross - floor_cross).abs() <= 0.06,
        "cross-cycle TRE {cross} mm against {floor_cross} mm"
    );
    assert_ne!(cal.verdict.status, Status::Fail, "{:?}", cal.verdict);
    assert!(
        !cal.verdict.reasons.iter().any(|r| r.contains("breath")),
        "{:?}",
        cal.verdict
    );
    // The phases pair frames of one breath state: the two curves' frames of a phase were
    // truly at rotations a small fraction of the breath's 1.5° apart (the simulator's truth,
    // not the markers), where phase = frame mod 90 pairs states far apart.
    let pairing = pairing_mismatch_deg(&ds, &cal);
    eprintln!("real rig: the curves' frames of a phase truly {pairing:.4}° apart (median)");
    assert!(pairing < 0.05, "{pairing}°");
    // Every breath listed, and every phased frame's phase within its breath.
    for f in cal.phasing.frames.iter() {
        if let Some(p) = f.phase {
            assert!((0.0..=90.0).contains(&p), "{f:?}");
        }
    }

    ds.meta.breathing = PhaseRule::Index;
    let by_index = calibrate(&ds, &config, &Progress::default()).expect("calibration");
    let index_pairing = pairing_mismatch_deg(&ds, &by_index);
    eprintln!(
        "real rig by index: frames of a phase truly {index_pairing:.4}° apart; verdict {:?}",
        by_index.verdict
    );
    assert!(
        index_pairing > 4.0 * pairing,
        "{index_pairing}° against {pairing}°"
    );
    assert_ne!(by_index.verdict.status, Status::Ok);
    assert!(
        by_index
            .verdict
            .reasons
            .iter()
            .any(|r| r.contains("breaths last")),
        "{:?}",
        by_index.verdict
    );
}

/// The median, over phases with a frame of each curve, of the angle between those two
/// frames' true rotations (°): how far apart in breath state a phase's frames truly are.
fn pairing_mismatch_deg(ds: &sonocal::Dataset, cal: &sonocal::calibrate::Calibration) -> f64 {
    let truth = ds.truth.as_ref().expect("truth");
    let mut e: Vec<f64> = cal
        .phases
        .iter()
        .filter_map(|p| {
            let [Some(a), Some(b)] = p.frames else {
                return None;
            };
            let r = |i: usize| {
                let f = &cal.frames[i];
                let rv = truth
                    .frame_rotation(f.sequence, f.frame)
                    .expect("frame truth");
                breast_rotation(RotationMode::Unit, &rv)
            };
            Some(rotation_angle_between(&r(a), &r(b)).to_degrees())
        })
        .collect();
    e.sort_by(f64::total_cmp);
    e[e.len() / 2]
}

/// `breathing.phase: "signal"`: a breathing belt recorded at 50 Hz on the frames' clock,
/// its value the breast's true breathing angle with 2 % noise — a signal the markers never
/// saw — phases the real rig's frames as well as their own motion does.
#[test]
fn a_breathing_signal_phases_the_frames() {
    use sonocal::recording::PhaseRule;
    let seed = 4;
    let mut cfg = sonocal::sim::Scenario::RealRig.config(Fidelity::Realistic, 3, seed);
    let plan = sonocal::sim::plan(&cfg);
    let m = &plan.motion;
    let rest = breast_rotation(RotationMode::Unit, &m.config.rest_rotation);
    let mut rng = sonocal::rng::SplitMix64::derive(seed, 99);
    let mut samples = Vec::new();
    for seq in 1..=2u8 {
        let start = m.sequence_start_s[seq as usize - 1];
        let end = start + m.frames(seq) as f64 / cfg.meta.fps;
        let mut t = start - 0.5;
        while t < end + 0.5 {
            let angle = rotation_angle_between(m.rotation_at(seq, t).matrix(), &rest);
            let value = angle.to_degrees() + 0.02 * 1.5 * rng.normal();
            samples.push([sonocal::recording::whole_ns(t + cfg.lag_s), value]);
            t += 0.02;
        }
    }
    cfg.meta.breathing = PhaseRule::Signal {
        file: "belt.csv".into(),
        samples: std::sync::Arc::new(samples),
    };
    let d = common::scratch("belt");
    let folder = d.join("rig");
    let sim = simulate(&cfg, &|| {});
    sonocal::io::dataset::write_dataset(&folder, false, &sim, &|| {}).expect("write");
    // Written as breathing.csv beside the tables, and read back from it.
    assert!(folder.join("breathing.csv").is_file());
    let ds = sonocal::io::dataset::read_dataset(&folder).expect("read");
    assert!(matches!(ds.meta.breathing, PhaseRule::Signal { .. }));
    let config = CalibrationConfig {
        seed,
        ..CalibrationConfig::default()
    };
    let by_signal = calibrate(&ds, &config, &Progress::default()).expect("signal");
    let mut motion = ds.clone();
    motion.meta.breathing = PhaseRule::Motion;
    let by_motion = calibrate(&motion, &config, &Progress::default()).expect("motion");
    let (a, b) = (
        pairing_mismatch_deg(&ds, &by_signal),
        pairing_mismatch_deg(&ds, &by_motion),
    );
    let rot = |c: &sonocal::calibrate::Calibration| {
        c.truth
            .as_ref()
            .and_then(|t| t.rotation_error_deg_median)
            .expect("rotations")
    };
    eprintln!(
        "belt: frames of a phase truly {a:.4}° apart (motion {b:.4}°); rotation median {:.4}° (motion {:.4}°); breaths {:?}",
        rot(&by_signal),
        rot(&by_motion),
        by_signal.phasing.breaths.iter().map(Vec::len).collect::<Vec<_>>()
    );
    assert!(a < 0.05, "{a}°");
    assert!(rot(&by_signal) <= rot(&by_motion) + 0.01);
    assert_eq!(by_signal.phasing.rule, "signal");
}

/// A ball hidden in one frame: that frame is reported with 3 of 4 markers, the other
/// three keep their identities (tracked from the previous frame), nothing is invented,
/// and the phase is still solved from the 7 markers it has.
#[test]
fn a_hidden_marker_is_reported_not_invented() {
    use sonocal::dataset::FrameSource;
    let mut ds = simulate(&SimConfig::new(Fidelity::Realistic, 1, 8), &|| {});
    let truth = ds.truth.clone().expect("truth");
    let target = ds
        .frames
        .iter()
        .position(|f| f.sequence == 1 && f.frame == 40)
        .expect("frame");
    let hidden = 2; // marker 3 of curve C1
    let [u, v] = truth.markers(1, 40).expect("truth")[hidden];
    let FrameSource::Memory(img) = &ds.frames[target].source else {
        panic!("in-memory frames")
    };
    let mut img = (**img).clone();
    // Paint the ball and its comet tail over with the dark gel level.
    for y in (v as i64 - 20).max(0)..(v as i64 + 70).min(img.height as i64) {
        for x in (u as i64 - 15)..(u as i64 + 16) {
            img.data[y as usize * img.width + x as usize] = 3;
        }
    }
    ds.frames[target].source = FrameSource::Memory(std::sync::Arc::new(img));

    let cal =
        calibrate(&ds, &CalibrationConfig::default(), &Progress::default()).expect("calibration");
    let short: Vec<_> = cal
        .frames_short()
        .map(|f| (f.sequence, f.frame, f.found()))
        .collect();
    assert_eq!(short, vec![(1, 40, 3)]);
    let fm = &cal.frames[target];
    assert!(fm.markers[hidden].is_none());
    for (i, m) in fm.markers.iter().enumerate().filter(|(i, _)| *i != hidden) {
        let m = m.expect("tracked");
        let t = truth.markers(1, 40).expect("truth")[i];
        assert!(
            ((m[0] - t[0]).powi(2) + (m[1] - t[1]).powi(2)).sqrt() < 1.0,
            "marker {i} misidentified"
        );
    }
    let phase = cal
        .phases
        .iter()
        .find(|p| p.cycle == 0 && p.phase == 40)
        .expect("phase 40");
    assert!(phase.solution.is_some());
    let json = result_json(&ds, &cal);
    assert_eq!(
        json["phases"][40]["markers_px"]["1"][hidden],
        serde_json::Value::Null
    );
    assert_eq!(
        json["frames_with_missing_markers"]
            .as_array()
            .expect("list")
            .len(),
        1
    );
}

/// The swarm now and then stops in a local minimum (about once in 1 700 runs on a phase
/// of this rig, F ≈ 744 mm² instead of 0.5): such an answer is implausible and the swarm
/// runs again on other draws. Over many phase keys of one phase, some need a restart and
/// none is left implausible.
#[test]
fn implausible_swarm_answers_are_restarted() {
    use sonocal::solve::{residual_rms, solve, SolverConfig, RESTART_RMS_MM};
    let ds = simulate(&SimConfig::new(Fidelity::Realistic, 2, 3), &|| {});
    let cfg = CalibrationConfig::default();
    let dets = sonocal::calibrate::detect_frames(&ds, &cfg, &|| {}).expect("detect");
    let frames = sonocal::calibrate::assign_identities(&ds, &dets, cfg.detector).expect("ids");
    let phases = solve_phases(&ds, &frames, &cfg, &|| {});
    let p = phases
        .iter()
        .find(|p| p.cycle == 1 && p.phase == 53)
        .expect("phase");
    let obs = sonocal::calibrate::observations(&ds, &frames, p.frames);
    let solver = SolverConfig {
        rotation: cfg.rotation,
        fitness: cfg.fitness,
        swarm: cfg.swarm,
        refine: cfg.refine,
        seed: sonocal::rng::fold_seed(cfg.seed),
    };
    let mut restarted = 0;
    for key in 0..12_000u32 {
        let s = solve(&solver, key, &obs).expect("solved");
        restarted += (s.restarts > 0) as usize;
        let rms = residual_rms(&solver, &s, &obs);
        assert!(
            rms <= RESTART_RMS_MM,
            "key {key}: RMS {rms} mm after {} restarts",
            s.restarts
        );
    }
    assert!(
        restarted > 0,
        "no key needed a restart: the test no longer exercises it"
    );
    eprintln!("{restarted} of 12000 phase keys needed a restart");
}

/// One cycle of the default phantom has three blocks of phases behind a marker's mean
/// residual: too few to call a mean "structure" (it was called on marker 4 of C1 at
/// "6 standard errors" with two degrees of freedom); with two cycles the rule applies.
#[test]
fn one_cycle_raises_no_mean_residual_warning() {
    let ds = simulate(&SimConfig::new(Fidelity::Realistic, 1, 1), &|| {});
    let cal = calibrate(&ds, &CalibrationConfig::default(), &Progress::default()).expect("cal");
    let flagged: Vec<&String> = cal
        .warnings
        .iter()
        .filter(|w| w.contains("standard errors"))
        .collect();
    assert!(flagged.is_empty(), "{flagged:?}");
    let u = cal.uncertainty.as_ref().expect("uncertainty");
    assert!(u.markers.iter().all(|m| m.observations == 90));
}

/// The verdict on a new user's usual mistakes, each made on the same simulated recording:
/// the recording as it is is `ok`; each mistake gives its reason and the hint that names
/// what to fix.
#[test]
fn the_verdict_names_the_usual_mistakes() {
    use sonocal::calibrate::verdict::Status;
    let seed = 2;
    let base = simulate(&SimConfig::new(Fidelity::Realistic, 2, seed), &|| {});
    let cfg = CalibrationConfig {
        seed,
        ..CalibrationConfig::default()
    };
    let judge = |ds: &sonocal::Dataset| {
        let cal = calibrate(ds, &cfg, &Progress::default()).expect("calibration");
        eprintln!("{:?}", cal.verdict);
        cal.verdict
    };
    let ok = judge(&base);
    assert_eq!(ok.status, Status::Ok, "{ok:?}");
    let has = |v: &sonocal::calibrate::verdict::Verdict, needles: &[&str]| {
        assert!(
            v.hints
                .iter()
                .chain(&v.reasons)
                .any(|h| needles.iter().all(|n| h.contains(n))),
            "{needles:?} in {v:?}"
        );
    };
    // A pixel spacing 4 % too large.
    let mut ds = base.clone();
    ds.meta.image.mm_per_px = ds.meta.image.mm_per_px.map(|k| k * 1.04);
    let v = judge(&ds);
    assert!(v.status >= Status::Check, "{v:?}");
    has(&v, &["check image.mm_per_px / image_to_probe"]);
    // Marker 2 of C1 measured 1.5 mm off where it is.
    let mut ds = base.clone();
    ds.meta.markers_mm[0][1][0] += 1.5;
    let v = judge(&ds);
    assert!(v.status >= Status::Check, "{v:?}");
    has(&v, &["marker 2 of curve C1"]);
    assert!(
        !v.hints.iter().any(|h| h.contains("of curve C2")),
        "a C1 marker blamed on C2: {v:?}"
    );
    // Ball 3 of curve C2 hidden in every frame (out of the image, under a shadow).
    let mut ds = base.clone();
    let truth = ds.truth.clone().expect("truth");
    for f in ds.frames.iter_mut().filter(|f| f.sequence == 2) {
        let sonocal::dataset::FrameSource::Memory(img) = &f.source else {
            panic!("in memory")
        };
        let mut img = (**img).clone();
        let [u, v] = truth.markers(2, f.frame).expect("truth")[2];
        for y in (v as usize).saturating_sub(25)..(v as usize + 25).min(img.height) {
            for x in (u as usize).saturating_sub(25)..(u as usize + 25).min(img.width) {
                img.data[y * img.width + x] = 0;
            }
        }
        f.source = sonocal::dataset::FrameSource::Memory(std::sync::Arc::new(img));
    }
    let v = judge(&ds);
    assert!(v.status >= Status::Check, "{v:?}");
    has(&v, &["the missing markers are on curve C2"]);
    assert!(
        !v.hints.iter().any(|h| h.contains("measure marker")),
        "a hidden ball blamed on a position: {v:?}"
    );
    // Breaths of 90 frames cut as if they lasted 75: the markers' motion says so.
    let mut ds = base.clone();
    ds.meta.frames_per_cycle = 75;
    let v = judge(&ds);
    assert!(v.status >= Status::Check, "{v:?}");
    has(
        &v,
        &["breaths last a median", "not the frames_per_cycle = 75"],
    );
    has(&v, &["set frames_per_cycle"]);
    // The tracker stopped before the end of curve 1's scan: its last frames left out.
    let mut ds = base.clone();
    let s1: Vec<f64> = ds
        .frames
        .iter()
        .filter(|f| f.sequence == 1)
        .map(|f| f.timestamp_s)
        .collect();
    let stop = s1[s1.len() * 3 / 4];
    ds.poses[0].retain(|p| p.timestamp_s < stop);
    sonocal::io::dataset::leave_out_frames_without_pose(
        &mut ds,
        std::path::Path::new("frames.csv"),
    )
    .expect("some frames remain");
    assert!(ds.frames_left_out > 0);
    let v = judge(&ds);
    assert!(v.status >= Status::Check, "{v:?}");
    has(&v, &["frames were left out: no tracker pose at their time"]);
    // A curve with no frames: not usable.
    let mut ds = base.clone();
    ds.frames.retain(|f| f.sequence == 1);
    let v = judge(&ds);
    assert_eq!(v.status, Status::Fail, "{v:?}");
    has(&v, &["curve C2 has no frames"]);
}
