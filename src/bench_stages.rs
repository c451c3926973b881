//! `sonocal bench`'s stage table: one whole calibration on the CPU, stage by stage
//! ([`crate::stopwatch`]), with the machine's floor under the stages that read every
//! frame (a copy of the same bytes). A part of [`super`].

use serde::Serialize;

use super::{time_ms, BenchReport};
use crate::calibrate::estimate::EstimateMode;
use crate::calibrate::{Backend, CalibrationConfig};
use crate::error::Result;
use crate::io::dataset::load_frame;
use crate::recording::Dataset;

/// One stage of a calibration.
#[derive(Debug, Clone, Serialize)]
pub struct StageTime {
    /// The stage's name (`estimation: lag scan` is inside `estimation`).
    pub stage: &'static str,
    /// Median wall time over the runs, ms.
    pub ms: f64,
    /// Its ratio to the machine's floor, where one is stated (the frames' bytes copied).
    pub over_floor: Option<f64>,
}

/// The stages of `calibrate_on` (CPU, offset and lag estimated) as medians of `repeat`
/// runs after a warm-up, and the time to copy every frame's bytes once (one core).
pub(super) fn stage_times(
    ds: &Dataset,
    config: &CalibrationConfig,
    repeat: usize,
) -> Result<(Vec<StageTime>, f64)> {
    let config = CalibrationConfig {
        estimate: EstimateMode::Auto,
        ..*config
    };
    let progress = crate::calibrate::Progress::default();
    let mut runs: Vec<Vec<(&'static str, f64)>> = Vec::new();
    for i in 0..=repeat.max(1) {
        let (r, stages) = crate::stopwatch::timed(|| {
            crate::calibrate::calibrate_on(ds, &config, Backend::Cpu, &progress)
        });
        r?;
        if i > 0 {
            runs.push(crate::stopwatch::totals(&stages));
        }
    }
    let imgs = ds
        .frames
        .iter()
        .map(|f| load_frame(ds, f))
        .collect::<Result<Vec<_>>>()?;
    let mut copy: Vec<u8> = Vec::new();
    let floor = time_ms(repeat.max(5), || {
        copy.clear();
        for img in &imgs {
            copy.extend_from_slice(&img.data);
        }
        std::hint::black_box(&copy);
        Ok(())
    })?;
    let names: Vec<&'static str> = runs
        .first()
        .map_or(Vec::new(), |r| r.iter().map(|s| s.0).collect());
    let stages = names
        .into_iter()
        .map(|stage| {
            let mut t: Vec<f64> = runs
                .iter()
                .map(|r| r.iter().find(|s| s.0 == stage).map_or(0.0, |s| s.1))
                .collect();
            t.sort_by(f64::total_cmp);
            let ms = t[t.len() / 2];
            StageTime {
                stage,
                ms,
                over_floor: (stage == "markers").then(|| ms / floor),
            }
        })
        .collect();
    Ok((stages, floor))
}

/// The stage table's lines, each stage followed by its timed parts (`stage: part`).
pub(super) fn table(r: &BenchReport, s: &mut String) {
    use std::fmt::Write;
    if r.stages.is_empty() {
        return;
    }
    {
        let whole: f64 = r
            .stages
            .iter()
            .filter(|s| !s.stage.contains(": "))
            .map(|s| s.ms)
            .sum();
        let _ = writeln!(
            s,
            "\none calibration on the CPU, stage by stage (offset and lag estimated, uncertainty, CR/TRE; median of {} runs): {whole:.1} ms in all",
            r.repeat
        );
        // Each stage, then the parts of it that were timed (`stage: part`).
        let part_of =
            |p: &StageTime, top: &str| p.stage.split_once(": ").is_some_and(|(t, _)| t == top);
        let ordered = r
            .stages
            .iter()
            .filter(|st| !st.stage.contains(": "))
            .flat_map(|st| {
                std::iter::once(st).chain(r.stages.iter().filter(move |p| part_of(p, st.stage)))
            });
        for st in ordered {
            let indent = if st.stage.contains(": ") {
                "    "
            } else {
                "  "
            };
            let floor = st.over_floor.map_or(String::new(), |f| {
                format!(
                    "  ({f:.1}× the floor: copying the frames' bytes, {:.2} ms)",
                    r.floor_frames_copy_ms
                )
            });
            let _ = writeln!(s, "{indent}{:<34} {:>8.2} ms{floor}", st.stage, st.ms);
        }
    }
}
