#![allow(clippy::panic)]

//! Shared by the GPU tests: the adapter, or a skip notice (a failure when
//! `SONOCAL_REQUIRE_GPU=1`, as in CI).

use sonocal::gpu::GpuContext;

pub mod live;

#[allow(dead_code)]
pub fn gpu() -> Option<GpuContext> {
    require(GpuContext::new())
}

/// [`gpu`] with its storage bindings held to `max_bytes`.
#[allow(dead_code)]
pub fn gpu_with_binding_limit(max_bytes: u32) -> Option<GpuContext> {
    require(GpuContext::with_binding_limit(max_bytes))
}

fn require(ctx: sonocal::Result<GpuContext>) -> Option<GpuContext> {
    match ctx {
        Ok(ctx) => {
            eprintln!("GPU test on {}", ctx.describe());
            Some(ctx)
        }
        Err(e) => {
            if std::env::var("SONOCAL_REQUIRE_GPU").is_ok_and(|v| v == "1") {
                panic!("SONOCAL_REQUIRE_GPU=1 but {e}");
            }
            // Straight to the terminal, past the harness's capture: a skip shows in every
            // run's output, not only in a failing test's.
            use std::io::Write;
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED GPU test {}: {e} (set SONOCAL_REQUIRE_GPU=1 to fail instead)",
                std::thread::current().name().unwrap_or("?")
            );
            None
        }
    }
}

/// One of the OpenCV golden images in tests/data/orb.
#[allow(dead_code)]
pub fn golden(name: &str) -> sonocal::GrayImage {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/orb");
    sonocal::io::png::read_gray8(&dir.join(name)).expect("golden image")
}

/// ORB's level-0 candidates: FAST corners (t = 20) 31 px inside the border.
#[allow(dead_code)]
pub fn orb_candidates(img: &sonocal::GrayImage) -> Vec<(u32, u32)> {
    let (w, h) = (img.width as u32, img.height as u32);
    sonocal::detect::fast::detect_in(img, 20, true, (30, 30, img.width - 30, img.height - 30))
        .iter()
        .filter(|c| c.x >= 31 && c.y >= 31 && c.x < w - 31 && c.y < h - 31)
        .map(|c| (c.x, c.y))
        .collect()
}

/// A `w × h` test image: uniform random speckle, or piecewise-constant 3×3 blocks (plenty
/// of exact ties and clean corners).
#[allow(dead_code)]
pub fn image(w: usize, h: usize, seed: u64, blocky: bool) -> sonocal::GrayImage {
    let mut r = sonocal::rng::SplitMix64::new(seed);
    let data = (0..w * h)
        .map(|i| {
            if blocky {
                let (x, y) = (i % w / 3, i / w / 3);
                (sonocal::rng::SplitMix64::derive(seed, (x * 7919 + y) as u64).next_u64() >> 56)
                    as u8
            } else {
                (r.next_u64() >> 56) as u8
            }
        })
        .collect();
    sonocal::GrayImage {
        width: w,
        height: h,
        data,
    }
}

/// Uniform random speckle.
#[allow(dead_code)]
pub fn random(w: usize, h: usize, seed: u64) -> sonocal::GrayImage {
    image(w, h, seed, false)
}

/// Drops `count` bright vertical bars (9 px wide, `tall` rows, a level drawn from
/// `levels`) at random places: streaks for the marker detector.
#[allow(dead_code)]
pub fn add_streaks(
    img: &mut sonocal::GrayImage,
    seed: u64,
    count: usize,
    tall: usize,
    levels: std::ops::RangeInclusive<u8>,
) {
    let (w, h) = (img.width, img.height);
    let mut r = sonocal::rng::SplitMix64::new(seed ^ 0x5eed);
    let span = (*levels.end() - *levels.start()) as u64 + 1;
    for _ in 0..count {
        let x0 = (r.next_u64() % w as u64) as usize;
        let y0 = (r.next_u64() % h as u64) as usize;
        let level = *levels.start() + (r.next_u64() % span) as u8;
        for y in y0..(y0 + tall).min(h) {
            for x in x0.saturating_sub(4)..(x0 + 5).min(w) {
                img.data[y * w + x] = level;
            }
        }
    }
}

/// A scratch folder that is removed with everything in it when dropped (a test leaves
/// the machine as it found it, passing or failing).
#[derive(Debug)]
pub struct Scratch(std::path::PathBuf);

impl std::ops::Deref for Scratch {
    type Target = std::path::Path;
    fn deref(&self) -> &std::path::Path {
        &self.0
    }
}

impl AsRef<std::path::Path> for Scratch {
    fn as_ref(&self) -> &std::path::Path {
        &self.0
    }
}

impl AsRef<std::ffi::OsStr> for Scratch {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.0.as_os_str()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A fresh scratch folder for this test binary's `name`, removed when dropped.
#[allow(dead_code)]
pub fn scratch(name: &str) -> Scratch {
    let d = std::env::temp_dir().join(format!("sonocal-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch folder");
    Scratch(d)
}

/// A file of the PLUS recordings in tests/data/plus.
#[allow(dead_code)]
pub fn plus_data(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/plus")
        .join(name)
}

/// The `sonocal` binary the tests run: this build's, or `SONOCAL_TEST_BIN` (to run the
/// tests against another build, e.g. an older commit's, and see which fail there).
#[allow(dead_code)]
pub fn binary() -> std::ffi::OsString {
    std::env::var_os("SONOCAL_TEST_BIN").unwrap_or_else(|| env!("CARGO_BIN_EXE_sonocal").into())
}

/// Runs the `sonocal` binary.
#[allow(dead_code)]
pub fn sonocal(args: &[&str]) -> std::process::Output {
    std::process::Command::new(binary())
        .args(args)
        .env("NO_COLOR", "1")
        // Mesa complains on stderr without one; the tests read stderr line by line.
        .env(
            "XDG_RUNTIME_DIR",
            std::env::var_os("XDG_RUNTIME_DIR").unwrap_or_else(|| "/tmp".into()),
        )
        .output()
        .expect("run sonocal")
}

/// Its stdout, after checking that it succeeded (else both streams in the failure).
#[allow(dead_code)]
pub fn ok(o: &std::process::Output) -> String {
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "{out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

/// A path as a command-line argument.
#[allow(dead_code)]
pub fn p(path: &std::path::Path) -> &str {
    path.to_str().expect("utf-8 path")
}

/// A JSON file, parsed.
#[allow(dead_code)]
pub fn json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).expect("json file")).expect("json")
}

/// Every frame's markers at their truth pixel positions (a simulated dataset), chained.
#[allow(dead_code)]
pub fn truth_pixel_frames(ds: &sonocal::Dataset) -> Vec<sonocal::calibrate::FrameMarkers> {
    let truth = ds.truth.as_ref().expect("truth");
    let markers: Vec<Vec<Option<[f64; 2]>>> = ds
        .frames
        .iter()
        .map(|f| {
            let m = truth.markers(f.sequence, f.frame).expect("truth pixels");
            m.iter().map(|p| Some(*p)).collect()
        })
        .collect();
    sonocal::calibrate::frames_with_markers(ds, &markers).expect("frames")
}

/// A tiny valid dataset: 64×48 frames, 2 frames per cycle, 1 cycle, tracker at 60 Hz.
#[allow(dead_code)]
pub fn tiny_dataset(dir: &std::path::Path) {
    let mut meta = sonocal::dataset::DatasetMeta::paper_default();
    meta.image.width = 64;
    meta.image.height = 48;
    meta.frames_per_cycle = 2;
    std::fs::write(
        dir.join("dataset.json"),
        sonocal::io::dataset::meta_json(&meta),
    )
    .expect("dataset.json");
    std::fs::create_dir_all(dir.join("frames")).expect("frames/");
    let img = sonocal::GrayImage {
        width: 64,
        height: 48,
        data: (0..64 * 48).map(|i| (i % 251) as u8).collect(),
    };
    let png = sonocal::io::png::encode_gray8(&img).expect("png");
    let mut frames = format!("{}\n", sonocal::io::dataset::FRAMES_HEADER);
    for s in 1..=2 {
        for f in 0..2 {
            let name = format!("frames/s{s}_{f}.png");
            std::fs::write(dir.join(&name), &png).expect("frame");
            frames.push_str(&format!("{s},{f},{},{name}\n", 0.1 + f as f64 / 30.0));
        }
    }
    std::fs::write(dir.join("frames.csv"), frames).expect("frames.csv");
    let mut poses = format!("{}\n", sonocal::io::dataset::POSES_HEADER);
    for s in 1..=2 {
        for k in 0..10 {
            poses.push_str(&format!(
                "{s},{},0.5822,-0.3791,0.7014,0.1651,224.74,-206.98,-2230.78\n",
                k as f64 / 60.0
            ));
        }
    }
    std::fs::write(dir.join("poses.csv"), poses).expect("poses.csv");
}

/// Checks a result JSON against schema/result.schema.json.
#[allow(dead_code)]
pub fn validate(v: &serde_json::Value) {
    let schema: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("schema/result.schema.json"),
        )
        .expect("schema"),
    )
    .expect("schema json");
    let validator = jsonschema::validator_for(&schema).expect("valid schema");
    let errors: Vec<String> = validator
        .iter_errors(v)
        .map(|e| format!("{} at {}", e, e.instance_path))
        .collect();
    assert!(
        errors.is_empty(),
        "result does not match schema/result.schema.json: {errors:?}"
    );
}

/// The contract of both GPU ORB paths: the same keypoints as the CPU (octave, position,
/// size, angle bit-exact; response within 1e-5 relative), each with the CPU's descriptor.
#[allow(dead_code)]
pub fn assert_same_orb(
    what: &str,
    gpu: &sonocal::detect::orb::OrbResult,
    cpu: &sonocal::detect::orb::OrbResult,
) {
    assert_eq!(
        gpu.keypoints.len(),
        cpu.keypoints.len(),
        "{what}: keypoint count"
    );
    assert_eq!(
        gpu.descriptors.len(),
        gpu.keypoints.len(),
        "{what}: descriptor count"
    );
    let index: std::collections::HashMap<(u32, u32, u32), usize> = cpu
        .keypoints
        .iter()
        .enumerate()
        .map(|(i, kp)| ((kp.octave, kp.x.to_bits(), kp.y.to_bits()), i))
        .collect();
    for (g, gd) in gpu.keypoints.iter().zip(&gpu.descriptors) {
        let i = *index
            .get(&(g.octave, g.x.to_bits(), g.y.to_bits()))
            .unwrap_or_else(|| panic!("{what}: GPU keypoint {g:?} not in the CPU set"));
        let c = &cpu.keypoints[i];
        assert_eq!(
            (g.size.to_bits(), g.angle.to_bits()),
            (c.size.to_bits(), c.angle.to_bits()),
            "{what}: {g:?} vs {c:?}"
        );
        assert!(
            (g.response - c.response).abs() <= 1e-5 * c.response.abs(),
            "{what}: response {g:?} vs {c:?}"
        );
        assert_eq!(gd, &cpu.descriptors[i], "{what}: descriptor of {g:?}");
    }
}

/// A small dataset that calibrates: the default rig, ideal, one cycle (180 frames),
/// simulated into `dir` (absent or empty).
#[allow(dead_code)]
pub fn simulated(dir: &std::path::Path) {
    simulated_with(dir, &[]);
}

/// [`simulated`] with further `simulate` arguments; a `--cycles` or `--fidelity` among
/// them replaces the default one.
#[allow(dead_code)]
pub fn simulated_with(dir: &std::path::Path, extra: &[&str]) {
    let mut args = vec!["simulate", p(dir)];
    for (flag, default) in [("--cycles", "1"), ("--fidelity", "ideal")] {
        if !extra.contains(&flag) {
            args.extend([flag, default]);
        }
    }
    args.extend_from_slice(extra);
    ok(&sonocal(&args));
}

/// A command refused as bad input: exit 1 and one `error:` line holding every needle,
/// which is returned.
#[allow(dead_code)]
pub fn refused(o: &std::process::Output, needles: &[&str]) -> String {
    let stderr = String::from_utf8_lossy(&o.stderr);
    let lines: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error")).collect();
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert_eq!(lines.len(), 1, "{stderr}");
    for n in needles {
        assert!(lines[0].contains(n), "{:?} lacks {n:?}", lines[0]);
    }
    lines[0].to_string()
}

/// The Python with pyigtl for the OpenIGTLink interop tests (`SONOCAL_PYTHON`; `.ci/run`
/// makes the venv), or `None` with the skip printed past the harness's capture; with
/// `SONOCAL_REQUIRE_PEERS=1` (CI) its absence fails the test.
#[allow(dead_code)]
pub fn python(test: &str) -> Option<String> {
    match std::env::var("SONOCAL_PYTHON") {
        Ok(p) if !p.is_empty() => Some(p),
        _ => {
            if std::env::var("SONOCAL_REQUIRE_PEERS").is_ok_and(|v| v == "1") {
                panic!(
                    "SONOCAL_REQUIRE_PEERS=1 but SONOCAL_PYTHON (a Python with pyigtl) is not set"
                );
            }
            use std::io::Write;
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED {test}: set SONOCAL_PYTHON to a Python with pyigtl (.ci/run does)"
            );
            None
        }
    }
}
