//! One policy for what every command writes (docs/formats.md, "Outputs"), checked before
//! any work: a file's folder must exist, a folder output's parent must; nothing already
//! there is replaced without `--force` (a device or a pipe is written through, never
//! replaced); `--force` replaces a folder only when it holds nothing but what sonocal
//! writes there; an output is never one of the command's inputs, a folder output never
//! holds one or lies inside an input folder, two outputs are never one path and a file
//! output never lies inside a folder output. Every input file is there and a regular
//! file before any work, too.

use std::path::{Path, PathBuf};

use sonocal::io;

use super::Command;

/// The name an output's pixel file goes by in messages.
const SIDECAR: &str = "OUTPUT's pixel file";

/// A folder a command writes whole (staged and renamed), with what `--force` may replace.
pub(crate) struct FolderOutput<'a> {
    pub path: &'a Path,
    pub owned: io::Owned,
}

impl Command {
    /// The files the command reads that an output must not replace: a dataset folder's
    /// own files and frames, a sequence file, a configuration.
    fn input_files(&self) -> Vec<PathBuf> {
        let dataset = |d: &Path| -> Vec<PathBuf> {
            if !d.is_dir() {
                // A sequence file, and a `.mhd`'s pixel files.
                let mut v = vec![d.to_path_buf()];
                v.extend(
                    [true, false]
                        .iter()
                        .filter_map(|&c| io::mha::sidecar_of(d, c)),
                );
                return v;
            }
            let mut v: Vec<PathBuf> = ["dataset.json", "frames.csv", "poses.csv", "truth.json"]
                .iter()
                .map(|n| d.join(n))
                .collect();
            if let Ok(rd) = std::fs::read_dir(d.join("frames")) {
                v.extend(rd.flatten().map(|e| e.path()));
            }
            v
        };
        let mut v = Vec::new();
        match self {
            Command::Calibrate {
                dataset: d, meta, ..
            } => {
                v.extend(dataset(d));
                v.extend(meta.clone());
            }
            Command::Serve { meta, .. } => v.extend(dataset(meta)),
            Command::IgtlReplay { input, meta, .. } => {
                v.extend(dataset(input));
                v.extend(meta.clone());
            }
            Command::Orb { image, .. } => v.push(image.clone()),
            Command::Temporal { video, tracker, .. } => {
                for f in std::iter::once(video).chain(tracker) {
                    v.extend(dataset(f));
                }
            }
            Command::Convert { input, meta, .. } => {
                v.extend(dataset(input));
                v.extend(meta.clone());
            }
            Command::Detect {
                input,
                config,
                reference,
                ..
            } => {
                v.extend(dataset(input));
                v.extend(config.clone());
                v.extend(reference.clone());
            }
            Command::Nwire {
                config,
                calibration,
                validation,
                baseline,
                ..
            } => {
                v.extend([config.clone(), calibration.clone(), validation.clone()]);
                v.extend(baseline.clone());
            }
            _ => {}
        }
        v
    }

    /// The files the command reads directly (not a dataset folder), by option: each must
    /// be a regular file before any work.
    fn input_file_options(&self) -> Vec<(&'static str, PathBuf)> {
        let mut v: Vec<(&'static str, PathBuf)> = Vec::new();
        let dataset = |name: &'static str, d: &Path| -> Option<(&'static str, PathBuf)> {
            (!d.is_dir()).then(|| (name, d.to_path_buf()))
        };
        match self {
            Command::Calibrate {
                dataset: d, meta, ..
            } => {
                v.extend(dataset("DATASET", d));
                v.extend(meta.clone().map(|m| ("--meta", m)));
            }
            Command::IgtlReplay { input, meta, .. } | Command::Convert { input, meta, .. } => {
                v.extend(dataset("INPUT", input));
                v.extend(meta.clone().map(|m| ("--meta", m)));
            }
            Command::Orb { image, .. } => v.push(("IMAGE", image.clone())),
            Command::Temporal { video, tracker, .. } => {
                v.push(("VIDEO", video.clone()));
                v.extend(tracker.clone().map(|m| ("--tracker", m)));
            }
            Command::Detect {
                input,
                config,
                reference,
                ..
            } => {
                v.extend(dataset("INPUT", input));
                v.extend(config.clone().map(|m| ("--config", m)));
                v.extend(reference.clone().map(|m| ("--reference", m)));
            }
            Command::Nwire {
                config,
                calibration,
                validation,
                baseline,
                ..
            } => {
                v.push(("--config", config.clone()));
                v.push(("--calibration", calibration.clone()));
                v.push(("--validation", validation.clone()));
                v.extend(baseline.clone().map(|m| ("--baseline", m)));
            }
            _ => {}
        }
        v
    }

    /// The dataset folders the command reads (a folder output may not lie inside one).
    fn input_folders(&self) -> Vec<PathBuf> {
        let d = match self {
            Command::Calibrate { dataset, .. } => dataset,
            Command::Convert { input, .. }
            | Command::IgtlReplay { input, .. }
            | Command::Detect { input, .. } => input,
            Command::Acquire {
                dataset: Some(d), ..
            } => d,
            _ => return Vec::new(),
        };
        if d.is_dir() {
            vec![d.clone()]
        } else {
            Vec::new()
        }
    }

    /// The files the command writes.
    fn output_files(&self) -> Vec<PathBuf> {
        self.output_file_options()
            .into_iter()
            .map(|o| o.1)
            .collect()
    }

    /// The files the command writes, by option.
    fn output_file_options(&self) -> Vec<(&'static str, PathBuf)> {
        let mut v: Vec<(&'static str, PathBuf)> = Vec::new();
        match self {
            Command::Demo { out, live, .. } => {
                let names: &[&str] = if *live {
                    &["result_live.json"]
                } else {
                    &["result.json", "result_paper_method.json", "theta.png"]
                };
                v.extend(names.iter().map(|n| ("--out", out.join(n))));
            }
            Command::Calibrate { json, figure, .. } | Command::Temporal { json, figure, .. } => {
                v.extend(json.clone().map(|p| ("--json", p)));
                v.extend(figure.clone().map(|p| ("--figure", p)));
            }
            Command::Serve { json, .. }
            | Command::Bench { json, .. }
            | Command::Compare { json, .. } => v.extend(json.clone().map(|p| ("--json", p))),
            Command::Orb { json, .. } | Command::Detect { json, .. } => {
                v.push(("--json", json.clone()))
            }
            Command::Nwire { json, itk, .. } => {
                v.push(("--json", json.clone()));
                v.extend(itk.clone().map(|p| ("--itk", p)));
            }
            Command::Convert {
                output,
                uncompressed,
                ..
            } if io::mha::is_sequence_file(output) => {
                v.push(("OUTPUT", output.clone()));
                // A MetaImage header's pixels: the pixel file follows the same policy.
                v.extend(io::mha::sidecar_of(output, !uncompressed).map(|p| (SIDECAR, p)));
            }
            _ => {}
        }
        v
    }

    /// The folders the command writes whole.
    fn output_folders(&self) -> Vec<FolderOutput<'_>> {
        fn dataset(path: &Path) -> FolderOutput<'_> {
            FolderOutput {
                path,
                owned: io::dataset::dataset_entry,
            }
        }
        match self {
            Command::Simulate { out, rig, .. } if rig.scenario == super::TANK_SCENARIO => {
                vec![FolderOutput {
                    path: out,
                    owned: io::recordings::tank_entry,
                }]
            }
            Command::Simulate {
                out, as_plus: true, ..
            } => vec![FolderOutput {
                path: out,
                owned: io::recordings::plus_dataset_entry,
            }],
            Command::Simulate { out, .. } => vec![dataset(out)],
            Command::Convert { output, .. } if !io::mha::is_sequence_file(output) => {
                vec![dataset(output)]
            }
            Command::Calibrate {
                export: Some(dir), ..
            } => vec![FolderOutput {
                path: dir,
                owned: super::plus::export_entry,
            }],
            _ => Vec::new(),
        }
    }

    /// Checks every output against the policy before the command runs; the one line
    /// to print when one fails.
    pub(crate) fn check_outputs(&self, force: bool) -> Result<(), String> {
        if let Command::Demo { out, keep_data, .. } = self {
            // The demo's own folder holds its outputs; it is created (its parent must
            // exist) and never replaced as a whole.
            match std::fs::metadata(out) {
                Ok(m) if !m.is_dir() => {
                    return Err(format!("{}: exists and is not a folder", out.display()))
                }
                Ok(_) if *keep_data => {
                    io::check_folder_output(
                        &out.join("dataset"),
                        force,
                        io::dataset::dataset_entry,
                    )
                    .map_err(|e| e.to_string())?;
                }
                Ok(_) => {}
                Err(_) => {
                    let parent = match out.parent() {
                        Some(p) if !p.as_os_str().is_empty() => p,
                        _ => Path::new("."),
                    };
                    if !parent.is_dir() {
                        return Err(format!(
                            "{}: the folder {} does not exist",
                            out.display(),
                            parent.display()
                        ));
                    }
                    return Ok(());
                }
            }
        }
        for (name, path) in self.output_file_options() {
            if name == SIDECAR && std::fs::symlink_metadata(&path).is_ok_and(|m| !m.is_file()) {
                return Err(format!(
                    "{}: the pixel file's name is taken by a link, a folder or a device; not replaced, even with --force",
                    path.display()
                ));
            }
        }
        for (name, path) in self.input_file_options() {
            io::check_input_file(&path).map_err(|e| format!("{name}: {e}"))?;
        }
        // No two outputs on one path, no file output inside a folder output.
        let files: Vec<(&str, PathBuf, PathBuf)> = self
            .output_file_options()
            .into_iter()
            .map(|(name, p)| {
                let real = resolved(&p);
                (name, p, real)
            })
            .collect();
        for (i, a) in files.iter().enumerate() {
            if let Some(b) = files[i + 1..].iter().find(|b| b.2 == a.2) {
                return Err(format!(
                    "{}: {} and {} name the same file; give each its own",
                    a.1.display(),
                    a.0,
                    b.0
                ));
            }
        }
        let inputs_all: Vec<PathBuf> = self
            .input_files()
            .iter()
            .filter_map(|i| std::fs::canonicalize(i).ok())
            .collect();
        let input_folders: Vec<PathBuf> = self
            .input_folders()
            .iter()
            .filter_map(|d| std::fs::canonicalize(d).ok())
            .collect();
        for f in self.output_folders() {
            let folder = resolved(f.path);
            if let Some(file) = files.iter().find(|x| x.2.starts_with(&folder)) {
                return Err(format!(
                    "{}: {} lies inside the output folder {}, which is written whole; put it elsewhere",
                    file.1.display(),
                    file.0,
                    f.path.display()
                ));
            }
            if let Some(inp) = inputs_all.iter().find(|i| i.starts_with(&folder)) {
                return Err(format!(
                    "{}: holds an input of this command ({}); an output folder never holds one, --force or not",
                    f.path.display(),
                    inp.display()
                ));
            }
            if let Some(d) = input_folders.iter().find(|d| folder.starts_with(d)) {
                return Err(format!(
                    "{}: lies inside the input folder {}; an output folder is written elsewhere, --force or not",
                    f.path.display(),
                    d.display()
                ));
            }
        }
        // Each input resolved once (a dataset lists every frame; none when nothing is
        // written), each output looked up.
        let outputs = self.output_files();
        let inputs: std::collections::HashMap<PathBuf, PathBuf> = if outputs.is_empty() {
            Default::default()
        } else {
            self.input_files()
                .into_iter()
                .filter_map(|i| std::fs::canonicalize(&i).ok().map(|real| (real, i)))
                .collect()
        };
        for out in outputs {
            let real = std::fs::canonicalize(&out).ok();
            if let Some(inp) = real.and_then(|r| inputs.get(&r)) {
                return Err(format!(
                    "{}: is one of the inputs ({}); not overwritten",
                    out.display(),
                    inp.display()
                ));
            }
            io::check_file_output(&out, force).map_err(|e| e.to_string())?;
        }
        for f in self.output_folders() {
            io::check_folder_output(f.path, force, f.owned).map_err(|e| e.to_string())?;
        }
        Ok(())
    }
}

/// Where `p` is once written: a path that exists resolved (links followed), else its
/// folder resolved with its name on it (a relative or linked folder compares the same).
fn resolved(p: &Path) -> PathBuf {
    if let Ok(real) = std::fs::canonicalize(p) {
        return real;
    }
    let parent = match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    match (std::fs::canonicalize(parent), p.file_name()) {
        (Ok(d), Some(n)) => d.join(n),
        _ => p.to_path_buf(),
    }
}
