//! One policy for what every command writes (docs/formats.md, "Outputs"), checked before
//! any work: a file's folder must exist, a folder output's parent must; nothing already
//! there is replaced without `--force` (a device or a pipe is written through, never
//! replaced); `--force` replaces a folder only when it holds nothing but what sonocal
//! writes there; an output is never one of the command's inputs.

use std::path::{Path, PathBuf};

use sonocal::io;

use super::Command;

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
                return vec![d.to_path_buf()];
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

    /// The files the command writes.
    fn output_files(&self) -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = Vec::new();
        match self {
            Command::Demo { out, live, .. } => {
                let names: &[&str] = if *live {
                    &["result_live.json"]
                } else {
                    &["result.json", "result_paper_method.json", "theta.png"]
                };
                v.extend(names.iter().map(|n| out.join(n)));
            }
            Command::Calibrate { json, figure, .. } => {
                v.extend(json.clone());
                v.extend(figure.clone());
            }
            Command::Serve { json, .. }
            | Command::Bench { json, .. }
            | Command::Compare { json, .. } => v.extend(json.clone()),
            Command::Orb { json, .. } | Command::Detect { json, .. } => v.push(json.clone()),
            Command::Nwire { json, itk, .. } => {
                v.push(json.clone());
                v.extend(itk.clone());
            }
            Command::Convert { output, .. } if io::mha::is_sequence_file(output) => {
                v.push(output.clone())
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
