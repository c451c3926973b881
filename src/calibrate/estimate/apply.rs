//! Applying the shared estimates to a calibration: the axial offset moved into every
//! frame's markers, the lag into every frame's pose, each solved phase refined again
//! (re-exported by [`crate::calibrate`]).

use crate::calibrate::config::CalibrationConfig;
use crate::calibrate::estimate::{EstimateMode, Estimated, FrameInput, PhaseInput, Problem};
use crate::calibrate::frames::{observations, FrameMarkers, PhaseResult};
use crate::detect::markers::Detector;
use crate::geometry::image_to_bracket;
use crate::recording::Dataset;
use crate::solve;

/// The estimation's frames: each frame's curve, time and markers.
pub(super) fn frame_inputs(ds: &Dataset, frames: &[FrameMarkers]) -> Vec<FrameInput> {
    frames
        .iter()
        .enumerate()
        .map(|(i, fm)| FrameInput {
            sequence: fm.sequence,
            timestamp_s: ds.frames.get(i).map_or(f64::NAN, |f| f.timestamp_s),
            markers: fm.markers.clone(),
        })
        .collect()
}

/// The solved phases' indices among `phases`, and each one's frames and parameters.
pub(super) fn solved_phases(phases: &[PhaseResult]) -> (Vec<usize>, Vec<PhaseInput>) {
    let solved: Vec<usize> = (0..phases.len())
        .filter(|&i| phases[i].solution.is_some())
        .collect();
    let inputs = solved
        .iter()
        .map(|&i| PhaseInput {
            frames: phases[i].frames,
            params: phases[i]
                .solution
                .as_ref()
                .map(|s| s.params.clone())
                .unwrap_or_default(),
        })
        .collect();
    (solved, inputs)
}

/// Estimates the shared parameters `config.estimate` asks for ([`crate::calibrate::estimate`]) and
/// applies what the data identify: every frame's markers move by the axial offset, its
/// chain takes the pose at the lag-shifted time (a frame without a tracker pose there
/// loses its markers, and `warnings` says so), and every solved phase is refined again
/// from the joint fit's rotation. `None` when nothing was asked.
pub fn estimate_and_apply(
    ds: &Dataset,
    frames: &mut [FrameMarkers],
    phases: &mut [PhaseResult],
    config: &CalibrationConfig,
    warnings: &mut Vec<String>,
) -> Option<Applied> {
    if config.estimate == EstimateMode::None || config.detector == Detector::Orb {
        return None;
    }
    let inputs = frame_inputs(ds, frames);
    let (solved, solved_inputs) = solved_phases(phases);
    let mut problem = Problem::new(
        &ds.meta,
        &ds.poses,
        &inputs,
        solved_inputs,
        config.rotation,
        config.fitness,
    );
    // Offline, the whole recording is there: the lag is first scanned over ±0.5 s — with
    // the full fitness; the paper's (each marker's zero coordinate alone) leaves the scan's
    // cost falling to an edge for any lag, so it keeps the local search.
    problem.wide_lag = config.fitness == crate::solve::FitnessMode::Full;
    let (est, fit) = super::estimate(&problem, config.estimate);
    if let Some(scan) = est.lag_scan.as_ref().filter(|s| s.alike_s.len() > 1) {
        if let Some(c) = scan.chosen_s {
            let others: Vec<String> = scan
                .alike_s
                .iter()
                .filter(|&&l| l != c)
                .map(|l| format!("{:+.1} ms", l * 1e3))
                .collect();
            warnings.push(format!(
                "the lag's scan finds other lags that fit alike ({}) beside {:+.1} ms beyond the given tracker_lag_s (an alias at the sweep's or the breath's period): the one nearest the given lag is kept",
                others.join(", "),
                c * 1e3
            ));
        }
    }
    let s = est.applied();
    // A lag the wide scan found far out: the sensitivities at it need the frames covered
    // around it.
    let problem = if s[1].abs() > super::RECENTRE_S {
        problem.recentred(s[1])
    } else {
        problem
    };
    let (mask, covariance) = super::error_covariance(&est, &fit);
    // How each phase moves with the shared parameters, for its uncertainty.
    let n_phases = phases.len();
    let mut lag_spread = vec![None; n_phases];
    if let Some(per) = &est.lag_spread {
        for (k, &i) in solved.iter().enumerate() {
            lag_spread[i] = per.get(k).copied().flatten();
        }
    }
    let spread = |problem: &Problem<'_>| {
        let sens = crate::stopwatch::stage("estimation: sensitivities", || {
            super::sensitivities(problem, s, mask)
        });
        let mut out = vec![None; n_phases];
        for (k, &i) in solved.iter().enumerate() {
            out[i] = sens[k].clone();
        }
        out
    };
    if s == [0.0, 0.0] {
        return Some(Applied {
            sensitivities: spread(&problem),
            estimated: est,
            covariance,
            lag_spread,
        });
    }
    let dv = s[0] / ds.meta.image.mm_per_px[1];
    // The lag on the nanosecond grid every timestamp is on; a frame whose shifted time
    // falls past the tracker's first or last sample by no more than the lag's own
    // uncertainty takes that sample.
    let lag = crate::recording::whole_ns(s[1]);
    let slack = est.lag_s.half_width.unwrap_or(0.0).max(1e-9);
    let mut lost = Vec::new();
    for (fm, f) in frames.iter_mut().zip(&ds.frames) {
        let t = crate::recording::whole_ns(ds.meta.tracker_time(f.timestamp_s) - lag);
        let samples = &ds.poses[fm.sequence as usize - 1];
        let clamped = match (samples.first(), samples.last()) {
            (Some(a), _) if t < a.timestamp_s && a.timestamp_s - t <= slack => a.timestamp_s,
            (_, Some(b)) if t > b.timestamp_s && t - b.timestamp_s <= slack => b.timestamp_s,
            _ => t,
        };
        match ds.pose_at(fm.sequence, clamped) {
            Ok(pose) => {
                fm.image_to_bracket = image_to_bracket(&ds.meta.image, &pose, &ds.meta.bracket);
                for m in fm.markers.iter_mut().flatten() {
                    m[1] += dv;
                }
            }
            Err(_) => {
                lost.push(format!("s{} f{}", fm.sequence, fm.frame));
                fm.markers.iter_mut().for_each(|m| *m = None);
            }
        }
    }
    if !lost.is_empty() {
        warnings.push(format!(
            "{} frames have no tracker pose at their lag-shifted time and are left out: {}{}",
            lost.len(),
            lost.iter().take(8).cloned().collect::<Vec<_>>().join(", "),
            if lost.len() > 8 { ", …" } else { "" }
        ));
    }
    let solver = config.solver();
    let polished = crate::stopwatch::stage("estimation: repolish", || {
        crate::par::map(&solved, |&i| {
            let obs = observations(ds, frames, phases[i].frames);
            let k = solved.iter().position(|&j| j == i);
            let start = k
                .and_then(|k| fit.params[k].clone())
                .or_else(|| phases[i].solution.as_ref().map(|s| s.params.clone()));
            match (start, &phases[i].solution) {
                (Some(start), Some(old)) if !obs.is_empty() => {
                    Some(solve::repolish(&solver, old, &start, &obs))
                }
                _ => None,
            }
        })
    });
    for (&i, sol) in solved.iter().zip(polished) {
        phases[i].solution = sol;
    }
    // The residual RMS of the calibration as applied (the fit's own iterate absorbs each
    // frame's drift; this one does not).
    let (mut sq, mut n) = (0.0, 0usize);
    let solver_mask = config.fitness;
    for &i in &solved {
        if let Some(sol) = &phases[i].solution {
            sq += sol.fitness;
            n += observations(ds, frames, phases[i].frames)
                .iter()
                .map(|o| o.mask(solver_mask).iter().filter(|k| **k).count())
                .sum::<usize>();
        }
    }
    let mut est = est;
    est.rms_after_mm = (sq / n.max(1) as f64).sqrt();
    let mut problem = problem;
    for (k, &i) in solved.iter().enumerate() {
        if let Some(sol) = &phases[i].solution {
            problem.phases[k].params = sol.params.clone();
        }
    }
    Some(Applied {
        sensitivities: spread(&problem),
        estimated: est,
        covariance,
        lag_spread,
    })
}

/// What [`estimate_and_apply`] estimated and applied.
#[derive(Debug, Clone)]
pub struct Applied {
    pub estimated: Estimated,
    /// Per phase, `∂θ/∂s` at the applied values for the parameters
    /// [`crate::calibrate::estimate::error_covariance`] covers (offset first).
    pub sensitivities: Vec<Option<nalgebra::DMatrix<f64>>>,
    /// Their error covariance about the applied values (`None`: nothing estimated).
    pub covariance: Option<nalgebra::DMatrix<f64>>,
    /// Per phase, what a lag the recording cannot fix may do to its rotation
    /// ([`crate::calibrate::estimate::Estimated::lag_spread`]; `None`: nothing).
    pub lag_spread: Vec<Option<[f64; 9]>>,
}
