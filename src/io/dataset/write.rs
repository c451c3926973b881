//! Writing a dataset folder (docs/formats.md): the tables and the frames' PNGs, staged in
//! a hidden sibling and renamed into place whole ([`crate::io::write_staged`]); a
//! simulation streamed into one a batch of frames at a time. Re-exported by
//! [`crate::io::dataset`] beside its readers.

use std::path::Path;

use super::meta::meta_json;
use super::read::{load_frame, FRAMES_HEADER, POSES_HEADER};
use crate::error::{Error, Result};
use crate::recording::{Dataset, FrameEntry, FrameSource, PhaseRule};

/// Writes a dataset folder with its frames as PNG, atomically: everything goes into a
/// hidden sibling folder that is renamed into place at the end. `out` must not exist or
/// be an empty folder; with `force`, an earlier dataset folder there is replaced
/// ([`crate::io::write_staged`]).
pub fn write_dataset(
    out: &Path,
    force: bool,
    ds: &Dataset,
    progress: &(dyn Fn() + Sync),
) -> Result<()> {
    crate::io::write_staged(out, force, dataset_entry, |staging| {
        write_into(staging, ds, progress)
    })
}

/// Simulates an acquisition straight into a dataset folder, a batch of frames at a time
/// (memory stays at one batch, whatever the cycles): the same folder as
/// [`write_dataset`] of [`crate::sim::simulate`], without holding every frame.
pub fn simulate_to_folder(
    out: &Path,
    force: bool,
    config: &crate::sim::SimConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<()> {
    const BATCH: usize = 64;
    let plan = crate::sim::plan(config);
    crate::io::write_staged(out, force, dataset_entry, |staging| {
        std::fs::create_dir_all(staging.join("frames")).map_err(|e| Error::io(staging, e))?;
        let mut frames = Vec::with_capacity(plan.frames.len());
        for batch in plan.frames.chunks(BATCH) {
            if crate::interrupt::interrupted() {
                return Err(Error::Invalid("interrupted: nothing written".into()));
            }
            crate::par::try_map(batch, |planned| -> Result<()> {
                let img = crate::sim::render_frame(config, planned);
                let path = staging.join(frame_file_name(planned.0, planned.1));
                let bytes =
                    crate::io::png::encode_gray8(&img).map_err(|m| Error::file(&path, m))?;
                std::fs::write(&path, bytes).map_err(|e| Error::io(&path, e))?;
                progress();
                Ok(())
            })?;
            frames.extend(batch.iter().map(|(seq, f, t, _)| FrameEntry {
                sequence: *seq,
                frame: *f,
                timestamp_s: *t,
                source: FrameSource::File(out.join(frame_file_name(*seq, *f))),
                line: 0,
            }));
        }
        let ds = Dataset {
            root: Some(out.to_path_buf()),
            meta: crate::sim::declared(config),
            frames,
            poses: plan.poses.clone(),
            truth: Some(plan.truth.clone()),
            warnings: Vec::new(),
            frames_left_out: 0,
        };
        write_tables(staging, &ds)
    })
}

/// Whether `name` is one a dataset folder's writer puts at its top (what `--force` may
/// replace): the four tables and `frames/`.
pub fn dataset_entry(name: &str) -> bool {
    matches!(
        name,
        "dataset.json" | "frames.csv" | "poses.csv" | "truth.json" | "breathing.csv" | "frames"
    )
}

/// A frame's PNG inside a dataset folder.
pub fn frame_file_name(sequence: u8, frame: u32) -> String {
    format!("frames/s{sequence}_{frame:05}.png")
}

fn write_into(dir: &Path, ds: &Dataset, progress: &(dyn Fn() + Sync)) -> Result<()> {
    std::fs::create_dir_all(dir.join("frames")).map_err(|e| Error::io(dir, e))?;
    // Frames: encode on all cores.
    let names: Vec<String> = ds
        .frames
        .iter()
        .map(|f| frame_file_name(f.sequence, f.frame))
        .collect();
    let jobs: Vec<(&FrameEntry, &String)> = ds.frames.iter().zip(&names).collect();
    crate::par::try_map(&jobs, |&(f, name)| -> Result<()> {
        let img = load_frame(ds, f)?;
        let path = dir.join(name);
        let bytes = crate::io::png::encode_gray8(&img).map_err(|m| Error::file(&path, m))?;
        std::fs::write(&path, bytes).map_err(|e| Error::io(&path, e))?;
        progress();
        Ok(())
    })?;
    write_tables(dir, ds)
}

/// Everything of a dataset folder but the frames' PNGs (already in `dir/frames` under
/// [`frame_file_name`]): dataset.json, poses.csv, frames.csv, truth.json, and a breathing
/// signal's breathing.csv.
pub fn write_tables(dir: &Path, ds: &Dataset) -> Result<()> {
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |e| Error::io(p, e)
    };
    // The frames and poses are written as tables: the recordings they came from are not named.
    // A breathing signal goes beside them as breathing.csv, whatever its name was.
    let breathing = match &ds.meta.breathing {
        PhaseRule::Signal { samples, .. } => {
            let mut text = String::from(super::BREATHING_HEADER);
            text.push('\n');
            for [t, v] in samples.iter() {
                text.push_str(&format!("{t},{v}\n"));
            }
            let path = dir.join(super::DEFAULT_BREATHING_CSV);
            std::fs::write(&path, text).map_err(io(&path))?;
            PhaseRule::Signal {
                file: super::DEFAULT_BREATHING_CSV.into(),
                samples: samples.clone(),
            }
        }
        other => other.clone(),
    };
    let tables = crate::recording::DatasetMeta {
        recordings: None,
        breathing,
        ..ds.meta.clone()
    };
    std::fs::write(dir.join("dataset.json"), meta_json(&tables))
        .map_err(io(&dir.join("dataset.json")))?;

    let mut poses = String::from(POSES_HEADER);
    poses.push('\n');
    for (i, list) in ds.poses.iter().enumerate() {
        for s in list {
            let q = s.ndi_quaternion;
            let t = s.pose.translation;
            poses.push_str(&format!(
                "{},{},{},{},{},{},{},{},{}\n",
                i + 1,
                s.timestamp_s,
                q[0],
                q[1],
                q[2],
                q[3],
                t.x,
                t.y,
                t.z
            ));
        }
    }
    std::fs::write(dir.join("poses.csv"), poses).map_err(io(&dir.join("poses.csv")))?;

    let mut frames = String::from(FRAMES_HEADER);
    frames.push('\n');
    for f in &ds.frames {
        let name = frame_file_name(f.sequence, f.frame);
        frames.push_str(&format!(
            "{},{},{},{}\n",
            f.sequence, f.frame, f.timestamp_s, name
        ));
    }
    std::fs::write(dir.join("frames.csv"), frames).map_err(io(&dir.join("frames.csv")))?;
    if let Some(t) = &ds.truth {
        let text = serde_json::to_string(t).map_err(|e| Error::Invalid(e.to_string()))?;
        std::fs::write(dir.join("truth.json"), text).map_err(io(&dir.join("truth.json")))?;
    }
    Ok(())
}
