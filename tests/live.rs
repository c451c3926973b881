//! The live engine's core fed directly (no transport): replaying a dataset in arrival
//! order gives `calibrate`'s per-phase results exactly, and bad input is rejected,
//! counted and survived.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use sonocal::calibrate::{calibrate, calibrate_on, Calibration, CalibrationConfig, GpuBackend};
use sonocal::dataset::Dataset;
use sonocal::estimate::EstimateMode;
use sonocal::io::dataset::load_frame;
use sonocal::live::{LiveCycle, LiveEngine, LiveOutput, LivePhase, Reject};
use sonocal::sim::{simulate, Fidelity, Scenario, SimConfig};
use sonocal::GrayView;

enum Event {
    /// Sequence, timestamp, the tracker's raw quaternion and translation.
    Pose(u8, f64, [f64; 4], [f64; 3]),
    Frame(usize),
}

/// A tracker row: sequence, timestamp, raw quaternion, translation.
type RawPose = (u8, f64, [f64; 4], [f64; 3]);

/// The raw tracker rows of a dataset folder's poses.csv, as an acquisition process
/// would publish them.
fn raw_poses(dir: &std::path::Path) -> Vec<RawPose> {
    std::fs::read_to_string(dir.join("poses.csv"))
        .expect("poses.csv")
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l
                .split(',')
                .map(|x| x.trim().parse().expect("number"))
                .collect();
            (
                v[0] as u8,
                v[1],
                [v[2], v[3], v[4], v[5]],
                [v[6], v[7], v[8]],
            )
        })
        .collect()
}

/// A simulated dataset written as a folder and read back, and its raw tracker rows.
fn dataset_folder(
    cycles: u32,
    seed: u64,
    fidelity: Fidelity,
    name: &str,
) -> (Dataset, Vec<RawPose>, common::Scratch) {
    rig_folder(&SimConfig::new(fidelity, cycles, seed), name)
}

/// The folder goes with the dataset (its frames are read from it) and is removed when
/// the test drops it.
fn rig_folder(cfg: &SimConfig, name: &str) -> (Dataset, Vec<RawPose>, common::Scratch) {
    let dir = common::scratch(&format!("live-{name}"));
    let ds = simulate(cfg, &|| {});
    sonocal::io::dataset::write_dataset(&dir, false, &ds, &|| {}).expect("write");
    let back = sonocal::io::dataset::read_dataset(&dir).expect("read");
    let raw = raw_poses(&dir);
    (back, raw, dir)
}

/// Every tracker sample and frame of the dataset in time order (a frame after the samples
/// at or before its timestamp, as a live stack delivers them).
fn arrival_order(ds: &Dataset, raw: &[RawPose]) -> Vec<(f64, Event)> {
    let mut ev: Vec<(f64, Event)> = Vec::new();
    for &(s, t, q, tr) in raw {
        ev.push((t, Event::Pose(s, t, q, tr)));
    }
    for (i, f) in ds.frames.iter().enumerate() {
        ev.push((f.timestamp_s, Event::Frame(i)));
    }
    ev.sort_by(|a, b| {
        a.0.total_cmp(&b.0)
            .then((matches!(a.1, Event::Frame(_))).cmp(&matches!(b.1, Event::Frame(_))))
    });
    ev
}

fn feed(engine: &mut LiveEngine, ds: &Dataset, e: &Event) -> Result<Vec<LiveOutput>, Reject> {
    match *e {
        Event::Pose(s, t, q, tr) => engine.on_pose(s as u32, t, q, tr),
        Event::Frame(i) => {
            let f = &ds.frames[i];
            let img = load_frame(ds, f).expect("frame");
            let view = GrayView::new(img.width, img.height, &img.data).expect("view");
            engine.on_frame(f.sequence as u32, f.frame, f.timestamp_s, view)
        }
    }
}

/// Every output of replaying the dataset in arrival order.
fn replay(
    engine: &mut LiveEngine,
    ds: &Dataset,
    raw: &[RawPose],
) -> (Vec<LivePhase>, Vec<LiveCycle>) {
    let mut phases = Vec::new();
    let mut cycles = Vec::new();
    let mut take = |outs: Vec<LiveOutput>| {
        for out in outs {
            match out {
                LiveOutput::Phase(p) => phases.push(*p),
                LiveOutput::Cycle(c) => cycles.push(*c),
                LiveOutput::Rejected(r) => panic!("rejected {r}"),
                LiveOutput::Fallback(why) => panic!("GPU fallback: {why}"),
            }
        }
    };
    for (_, e) in arrival_order(ds, raw) {
        take(feed(engine, ds, &e).expect("accepted"));
        take(engine.poll());
    }
    take(engine.flush());
    (phases, cycles)
}

/// The live phases and cycles equal the offline calibration bit for bit.
fn assert_same(phases: &[LivePhase], cycles: &[LiveCycle], offline: &Calibration) {
    assert_eq!(
        phases.len(),
        offline.phases.len(),
        "every phase recalibrated"
    );
    for p in phases {
        let o = offline
            .phases
            .iter()
            .find(|o| o.cycle == p.cycle && o.phase == p.phase)
            .expect("phase offline");
        let (a, b) = (
            p.solution.as_ref().expect("live"),
            o.solution.as_ref().expect("offline"),
        );
        assert_eq!(a.params, b.params, "cycle {} phase {}", p.cycle, p.phase);
        assert_eq!(a.fitness.to_bits(), b.fitness.to_bits());
        for s in 0..2 {
            let fo = &offline.frames[o.frames[s].expect("frame")];
            assert_eq!(p.frames[s].as_ref().expect("frame").markers, fo.markers);
        }
    }
    assert_eq!(cycles.len(), 2);
    assert!(cycles[0].cross_cycle.is_none() && cycles[1].cross_cycle.is_some());
    let cc = cycles[1].cross_cycle.expect("cross");
    let oc = offline.evaluation.cross_cycle.expect("offline cross");
    assert!(
        (cc.tre_mm - oc.tre_mm).abs() < 1e-12 && (cc.cr_mm - oc.cr_mm).abs() < 1e-12,
        "{cc:?} vs {oc:?}"
    );
}

/// Replays the dataset into a fresh engine and checks it against the offline calibration
/// ([`assert_same`]), without shared-parameter estimation (live, each cycle's phases use the
/// estimates refreshed from the cycles before it: `live_estimates_*` below).
fn replay_as_offline(ds: &Dataset, raw: &[RawPose]) -> (LiveEngine, Calibration) {
    let cfg = CalibrationConfig {
        estimate: EstimateMode::None,
        ..CalibrationConfig::default()
    };
    let offline = calibrate(ds, &cfg, &Default::default()).expect("offline");
    let mut engine = LiveEngine::new(ds.meta.clone(), cfg);
    let (phases, cycles) = replay(&mut engine, ds, raw);
    assert_same(&phases, &cycles, &offline);
    (engine, offline)
}

#[test]
fn replay_gives_the_offline_answers() {
    let (ds, raw, _dir) = dataset_folder(2, 4, Fidelity::Realistic, "replay");
    let (engine, _) = replay_as_offline(&ds, &raw);
    assert_eq!(engine.counts.rejected, 0);
    assert_eq!(engine.counts.phases, 180);
    assert_eq!(engine.backend().name, "cpu");
}

/// A lag given in dataset.json (`tracker_lag_s`) is applied live as offline: each frame
/// takes its pose at `t − lag`, the answers bit for bit the offline ones — and they are not
/// the answers without it.
#[test]
fn a_given_lag_is_applied_live_as_offline() {
    // The robot sweeps the probe along the curve: a lag then moves each frame's pose
    // (a probe held still against the breast hides it, docs/estimation.md).
    let mut sim = SimConfig::new(Fidelity::Realistic, 2, 6);
    sim.motion.sweep_mm = 10.0;
    sim.lag_s = 0.065;
    sim.meta.tracker_lag_s = 0.065;
    let (ds, raw, _dir) = rig_folder(&sim, "given-lag");
    assert_eq!(ds.meta.tracker_lag_s, 0.065, "read back from dataset.json");
    let (_, offline) = replay_as_offline(&ds, &raw);
    let cfg = offline.config;
    let mut unlagged = ds.clone();
    unlagged.meta.tracker_lag_s = 0.0;
    let without = calibrate(&unlagged, &cfg, &Default::default()).expect("without");
    let rot = |c: &Calibration| {
        c.truth
            .as_ref()
            .and_then(|t| t.rotation_error_deg_median)
            .expect("truth")
    };
    // Measured (seed 6): 0.17° with the lag given, 1.2° without.
    assert!(
        rot(&offline) < 0.3 && rot(&without) > 2.0 * rot(&offline),
        "rotation error median with the lag {}°, without {}°",
        rot(&offline),
        rot(&without)
    );
}

/// On the GPU, frame by frame and phase by phase, the live engine gives what the
/// offline GPU calibration (batches of 180 frames, 90 phases) gives, bit for bit.
#[test]
fn replay_on_the_gpu_gives_the_offline_gpu_answers() {
    let Some(ctx) = common::gpu() else { return };
    let gpu = GpuBackend::new(ctx).expect("kernels");
    let (ds, raw, _dir) = dataset_folder(2, 5, Fidelity::Realistic, "replay-gpu");
    let cfg = CalibrationConfig {
        estimate: EstimateMode::None,
        ..CalibrationConfig::default()
    };
    let offline = calibrate_on(&ds, &cfg, gpu.backend(), &Default::default()).expect("offline");
    assert_eq!(
        offline.backend.stages,
        ["markers", "swarm"],
        "{:?}",
        offline.backend
    );
    let mut engine = LiveEngine::new(ds.meta.clone(), cfg);
    engine.use_gpu(gpu);
    let (phases, cycles) = replay(&mut engine, &ds, &raw);
    assert_same(&phases, &cycles, &offline);
    assert_eq!(engine.backend().stages, ["markers", "swarm"]);
    assert_eq!(engine.backend().fallback, None);
}

/// Live, the shared parameters are refreshed at each cycle's end from the cycles seen so
/// far and published with the cycle; the phases of later cycles are solved with them. On
/// a rig whose frames are stamped 40 ms late and whose robot sweeps the probe: once
/// three cycles are in, the lag is identified within ±4 ms, and the fourth cycle's
/// rotations (solved with it) are closer to the truth than the first's (solved with none).
#[test]
fn live_estimates_refresh_per_cycle_and_reach_later_cycles() {
    let rig = Scenario::Lag.config(Fidelity::Realistic, 4, 6);
    let (ds, raw, _dir) = rig_folder(&rig, "estimates");
    let mut engine = LiveEngine::new(ds.meta.clone(), CalibrationConfig::default());
    let (phases, cycles) = replay(&mut engine, &ds, &raw);
    assert_eq!(phases.len(), 360);
    assert_eq!(cycles.len(), 4, "every cycle published");
    for c in &cycles {
        let e = c.estimated.as_ref().expect("refreshed");
        eprintln!(
            "after cycle {}: offset {:?} ± {:?}, lag {:?} ± {:?}",
            c.cycle, e.offset_mm.fitted, e.offset_mm.half_width, e.lag_s.fitted, e.lag_s.half_width,
        );
    }
    let third = cycles[2].estimated.as_ref().expect("refreshed");
    let lag = third
        .lag_s
        .value
        .expect("the lag identified from three cycles");
    assert!((lag - rig.lag_s).abs() <= 0.004, "lag {lag} s");
    // Cycle 3's phases used what cycles 0–2 gave; cycle 3's own refresh waits for a
    // later cycle.
    assert_eq!(engine.shared_applied(), third.applied());
    // Rotation errors of the first and the last cycle's phases.
    let truth = ds.truth.as_ref().expect("truth");
    let unit = sonocal::geometry::RotationMode::Unit;
    let err = |cycle: u32| -> f64 {
        let e: Vec<f64> = phases
            .iter()
            .filter(|p| p.cycle == cycle)
            .filter_map(|p| {
                let s = p.solution.as_ref()?;
                let t =
                    sonocal::geometry::breast_rotation(unit, &truth.rotation(p.cycle, p.phase)?);
                let r = sonocal::geometry::breast_rotation(unit, &s.params);
                Some(sonocal::geometry::rotation_angle_between(&r, &t).to_degrees())
            })
            .collect();
        sonocal::eval::median(&e).expect("phases")
    };
    let (first, last) = (err(0), err(3));
    eprintln!("median rotation error: cycle 0 {first:.3}°, cycle 3 {last:.3}°");
    assert!(last < first, "cycle 3 {last}° vs cycle 0 {first}°");
}

/// A GPU stage that refuses the work (more markers than the GPU detector returns) is
/// done on the CPU, reported once, and the engine continues on the CPU.
#[test]
fn a_failing_gpu_stage_falls_back_to_the_cpu_and_says_so() {
    let Some(ctx) = common::gpu() else { return };
    let gpu = GpuBackend::new(ctx).expect("kernels");
    let mut meta = sonocal::DatasetMeta::paper_default();
    meta.markers_mm[0] = (0..sonocal::gpu::markers::MAX_OUT + 1)
        .map(|i| [9.0 * i as f64, 0.0, 0.0])
        .collect();
    let (w, h) = (meta.image.width as usize, meta.image.height as usize);
    let mut engine = LiveEngine::new(meta, CalibrationConfig::default());
    engine.use_gpu(gpu);
    let img = vec![0u8; w * h];
    let view = GrayView::new(w, h, &img).expect("view");
    let out = engine.on_frame(1, 0, 0.0, view).expect("accepted");
    let why: Vec<&String> = out
        .iter()
        .filter_map(|o| match o {
            LiveOutput::Fallback(w) => Some(w),
            _ => None,
        })
        .collect();
    assert_eq!(why.len(), 1, "{out:?}");
    assert!(
        why[0].contains("sequence 1 frame 0") && why[0].contains("continues on the CPU"),
        "{}",
        why[0]
    );
    assert_eq!(engine.counts.frames, 1, "the frame was detected on the CPU");
    let again = engine.on_frame(1, 1, 0.1, view).expect("accepted");
    assert!(
        !again.iter().any(|o| matches!(o, LiveOutput::Fallback(_))),
        "reported once: {again:?}"
    );
    assert!(engine.backend().fallback.is_some());
}

#[test]
fn bad_input_is_rejected_counted_and_survived() {
    let (ds, raw, _dir) = dataset_folder(1, 5, Fidelity::Ideal, "bad");
    let cfg = CalibrationConfig::default();
    let mut engine = LiveEngine::new(ds.meta.clone(), cfg);
    let order = arrival_order(&ds, &raw);
    let half = order.len() / 2;
    let mut solved = 0;
    let mut wild = 0;
    for (k, (_, e)) in order.iter().enumerate() {
        if k == half {
            let img = vec![0u8; 64 * 48];
            let small = GrayView::new(64, 48, &img).expect("view");
            assert!(matches!(
                engine.on_frame(1, 10_000, 1.0, small),
                Err(Reject::Size { .. })
            ));
            assert!(matches!(
                engine.on_frame(3, 0, 1.0, small),
                Err(Reject::Sequence(3))
            ));
            assert!(matches!(
                engine.on_pose(1, f64::NAN, [1.0, 0.0, 0.0, 0.0], [0.0; 3]),
                Err(Reject::Pose { .. })
            ));
            assert!(matches!(
                engine.on_pose(2, 0.5, [1.0, 0.0, 0.0, f64::NAN], [0.0; 3]),
                Err(Reject::Pose { .. })
            ));
            assert!(matches!(
                engine.on_pose(2, 1.0, [2.0, 0.0, 0.0, 0.0], [0.0; 3]),
                Err(Reject::Pose { .. })
            ));
            assert!(matches!(
                engine.on_pose(1, -5.0, [1.0, 0.0, 0.0, 0.0], [0.0; 3]),
                Err(Reject::Backwards { .. })
            ));
            let frame = vec![0u8; ds.meta.image.width as usize * ds.meta.image.height as usize];
            let full = GrayView::new(
                ds.meta.image.width as usize,
                ds.meta.image.height as usize,
                &frame,
            )
            .expect("view");
            assert!(matches!(
                engine.on_frame(1, 0, 0.0, full),
                Err(Reject::Order { .. })
            ));
            // A tracker translation beyond ±100 m is refused as poses.csv's is.
            let (_, _, q, tr) = raw[0];
            assert!(matches!(
                engine.on_pose(2, 1.0, q, [tr[0] * 1e300, tr[1], tr[2]]),
                Err(Reject::Pose { .. })
            ));
            assert_eq!(engine.counts.rejected, 8);
            // One wild value costs itself only: a tracker sample stamped 2³² s and a
            // frame numbered 2³²−1 are held, then dropped as wild when the next of their
            // stream comes before them (every later one was refused as going back).
            assert!(engine.on_pose(2, 4294967295.5, q, tr).is_ok());
            assert!(engine.on_frame(2, u32::MAX, 4.0, full).is_ok());
        }
        for out in feed(&mut engine, &ds, e).expect("accepted") {
            solved += matches!(out, LiveOutput::Phase(_)) as usize;
            if let LiveOutput::Rejected(r) = out {
                assert!(matches!(r, Reject::Wild { sequence: 2, .. }), "{r}");
                wild += 1;
            }
        }
    }
    for out in engine.flush() {
        solved += matches!(out, LiveOutput::Phase(_)) as usize;
    }
    assert_eq!(wild, 2, "both wild values dropped");
    assert_eq!(engine.counts.rejected, 10);
    assert_eq!(solved, 90, "every phase still recalibrated");
}

/// Every buffer the engine keeps is bounded, whatever arrives: a tracker flood with no
/// frames, and frames of one curve whose partner never comes, are shed past their
/// bounds and counted.
#[test]
fn the_engines_buffers_are_bounded() {
    use sonocal::live::{MAX_POSES, MAX_UNPAIRED, POSE_WINDOW_S};
    let mut meta = sonocal::DatasetMeta::paper_default();
    meta.image.width = 64;
    meta.image.height = 48;
    let mut engine = LiveEngine::new(meta, CalibrationConfig::default());
    let q = [0.5822, -0.3791, 0.7014, 0.1651];
    let tr = [224.74, -206.98, -2230.78];
    // 60 s of a 10 kHz tracker on both sequences: past the window and the count cap.
    for k in 0..600_000u32 {
        engine
            .on_pose(1 + k % 2, (k / 2) as f64 * 1e-4, q, tr)
            .expect("accepted");
    }
    let b = engine.buffered();
    for s in 0..2 {
        assert!(b.poses[s] <= MAX_POSES + MAX_POSES / 8, "{b:?}");
        assert!(
            b.estimation_poses[s] <= (POSE_WINDOW_S * 1e4) as usize + 1024,
            "{b:?}"
        );
    }
    assert!(engine.counts.poses_shed >= 600_000 - 2 * (MAX_POSES + MAX_POSES / 8) as u64);
    // Frames of curve 1 only, each with its tracker sample: their phases never complete.
    let black = vec![0u8; 64 * 48];
    let view = GrayView::new(64, 48, &black).expect("view");
    let n = MAX_UNPAIRED as u32 + 2_000;
    for k in 0..n {
        let t = 100.0 + k as f64 / 30.0;
        engine.on_pose(1, t, q, tr).expect("pose");
        engine.on_frame(1, k, t, view).expect("frame");
    }
    let b = engine.buffered();
    assert!(b.unpaired <= MAX_UNPAIRED, "{b:?}");
    assert!(engine.counts.unpaired_shed >= 1_999, "{:?}", engine.counts);
    assert!(b.waiting[0] <= sonocal::live::MAX_WAITING, "{b:?}");
}

/// Frames whose tracker never comes do not pile up without bound: past
/// `MAX_WAITING` the oldest is rejected and said so.
#[test]
fn frames_without_a_tracker_are_not_kept_forever() {
    let meta = sonocal::DatasetMeta::paper_default();
    let (w, h) = (meta.image.width as usize, meta.image.height as usize);
    let mut engine = LiveEngine::new(meta, CalibrationConfig::default());
    let black = vec![0u8; w * h];
    let view = GrayView::new(w, h, &black).expect("view");
    let mut rejected = Vec::new();
    for k in 0..=sonocal::live::MAX_WAITING as u32 {
        for out in engine
            .on_frame(1, k, k as f64 / 30.0, view)
            .expect("accepted")
        {
            if let LiveOutput::Rejected(r) = out {
                rejected.push(r);
            }
        }
    }
    assert_eq!(rejected.len(), 1, "{rejected:?}");
    assert!(
        matches!(rejected[0], Reject::NoPose { frame: 0, .. }),
        "{:?}",
        rejected[0]
    );
    assert_eq!(engine.counts.rejected, 1);
}
