//! One policy for every output (docs/formats.md, "Outputs"): checked before any work,
//! never replacing what is there without `--force`, never a device, a pipe, a symlink or
//! an input replaced by a regular file, folders written whole, nothing left behind by an
//! interrupted writer (issue #11).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

use common::{ok, p, refused, scratch, sonocal, tiny_dataset, validate};

/// The names in a folder, sorted (hidden ones included).
fn names(dir: &std::path::Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .expect("read_dir")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// Output paths are checked before any work, errors name the path once, an input is
/// never overwritten, and a device, a pipe or a symlink is not replaced by a regular
/// file (issue #11).
#[test]
fn outputs_are_checked_first_and_never_replace_what_they_should_not() {
    use std::os::unix::fs::FileTypeExt;
    let d = scratch("outputs");
    common::simulated(&d);
    let ds = d.to_str().expect("utf8");
    let one_error = |o: &std::process::Output, needles: &[&str]| {
        let line = refused(o, needles);
        // The system's message once, not repeated as a cause.
        assert!(line.matches("os error").count() <= 1, "{line}");
    };
    // A missing folder: refused before the calibration (no "backend:" line, nothing run).
    let missing = d.join("no/such/r.json");
    let o = sonocal(&["calibrate", ds, "--json", missing.to_str().expect("utf8")]);
    one_error(&o, &["does not exist", "no/such"]);
    assert!(!String::from_utf8_lossy(&o.stderr).contains("backend:"));
    // A folder in the file's place.
    let o = sonocal(&["calibrate", ds, "--json", ds]);
    one_error(&o, &["is a folder"]);
    // One of the inputs.
    let meta = d.join("dataset.json");
    let before = std::fs::read(&meta).expect("dataset.json");
    let o = sonocal(&["calibrate", ds, "--json", meta.to_str().expect("utf8")]);
    one_error(&o, &["is one of the inputs"]);
    assert_eq!(std::fs::read(&meta).expect("dataset.json"), before);
    // A device stays a device.
    let o = sonocal(&["calibrate", ds, "--json", "/dev/null"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(std::fs::metadata("/dev/null")
        .expect("/dev/null")
        .file_type()
        .is_char_device());
    // A symlink is kept and its target replaced.
    let real = d.join("real.json");
    std::fs::write(&real, "old").expect("write");
    let link = d.join("link.json");
    std::os::unix::fs::symlink("real.json", &link).expect("symlink");
    let o = sonocal(&["calibrate", ds, "--json", link.to_str().expect("utf8")]);
    one_error(&o, &["link.json", "exists; pass --force"]);
    assert_eq!(std::fs::read_to_string(&real).expect("real"), "old");
    let o = sonocal(&[
        "calibrate",
        ds,
        "--json",
        link.to_str().expect("utf8"),
        "--force",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(std::fs::symlink_metadata(&link)
        .expect("link")
        .file_type()
        .is_symlink());
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&real).expect("real")).expect("json");
    validate(&v);
    // A symlink to nothing is refused, and nothing is created.
    let dangling = d.join("dangling.json");
    std::os::unix::fs::symlink("nowhere/x.json", &dangling).expect("symlink");
    let o = sonocal(&["calibrate", ds, "--json", dangling.to_str().expect("utf8")]);
    one_error(&o, &["symbolic link to nothing"]);
}

/// A file that is there is refused without `--force`, before the work, and left as it
/// was; with `--force` it is replaced.
#[test]
fn existing_files_need_force() {
    let d = scratch("force-files");
    common::simulated(&d);
    let ds = p(&d);
    let json = d.join("r.json");
    let fig = d.join("t.png");
    std::fs::write(&json, "mine").expect("write");
    std::fs::write(&fig, "mine too").expect("write");
    for (flag, path) in [("--json", &json), ("--figure", &fig)] {
        let o = sonocal(&["calibrate", ds, flag, p(path)]);
        refused(&o, &[p(path), "exists; pass --force to replace it"]);
        assert!(!String::from_utf8_lossy(&o.stdout).contains("rotation"));
    }
    assert_eq!(std::fs::read_to_string(&json).expect("r.json"), "mine");
    assert_eq!(std::fs::read_to_string(&fig).expect("t.png"), "mine too");
    let o = sonocal(&[
        "calibrate",
        ds,
        "--json",
        p(&json),
        "--figure",
        p(&fig),
        "--force",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    validate(&common::json(&json));
    assert!(std::fs::read(&fig).expect("t.png").starts_with(b"\x89PNG"));
    // A sequence file `convert` would replace.
    let mha = d.join("c.mha");
    std::fs::write(&mha, "mine").expect("write");
    refused(
        &sonocal(&["convert", ds, p(&mha)]),
        &["c.mha", "pass --force"],
    );
    assert_eq!(std::fs::read_to_string(&mha).expect("c.mha"), "mine");
    assert!(sonocal(&["convert", ds, p(&mha), "--force"])
        .status
        .success());
    assert!(std::fs::read(&mha)
        .expect("c.mha")
        .starts_with(b"ObjectType"));
    // The demo's files in its folder: refused before anything is simulated.
    let demo = d.join("demo");
    std::fs::create_dir(&demo).expect("demo/");
    std::fs::write(demo.join("result.json"), "mine").expect("write");
    let t = Instant::now();
    let o = sonocal(&["demo", "--out", p(&demo), "--backend", "cpu"]);
    refused(&o, &["result.json", "pass --force"]);
    assert!(
        t.elapsed() < Duration::from_secs(20),
        "refused only after work"
    );
    assert_eq!(names(&demo), ["result.json"]);
    // A missing parent is named, for a file and for a folder output alike.
    refused(
        &sonocal(&["demo", "--out", p(&d.join("no/demo"))]),
        &["does not exist"],
    );
    refused(
        &sonocal(&["simulate", p(&d.join("no/sim"))]),
        &["no", "does not exist"],
    );
}

/// A folder output (a dataset, an export) is refused when it is there and not empty,
/// replaced whole with `--force` when it holds only what sonocal writes there, and never
/// replaced when it holds anything else.
#[test]
fn folders_are_written_whole_and_replaced_only_when_sonocal_wrote_them() {
    let d = scratch("force-folders");
    let sim = d.join("sim");
    common::simulated(&sim);
    let before = std::fs::read(sim.join("poses.csv")).expect("poses.csv");
    // Refused before simulating: nothing printed as written, the folder as it was.
    let o = sonocal(&["simulate", p(&sim), "--cycles", "1", "--seed", "2"]);
    refused(&o, &["sim", "exists and is not empty; pass --force"]);
    assert!(!String::from_utf8_lossy(&o.stdout).contains("wrote"));
    assert_eq!(
        std::fs::read(sim.join("poses.csv")).expect("poses.csv"),
        before
    );
    ok(&sonocal(&[
        "simulate",
        p(&sim),
        "--cycles",
        "1",
        "--seed",
        "2",
        "--force",
    ]));
    assert_ne!(
        std::fs::read(sim.join("poses.csv")).expect("poses.csv"),
        before
    );
    // Nothing beside it but the folder: no staging or old copy left.
    assert_eq!(names(&d), ["sim"]);
    // A folder with something else in it is not a dataset sonocal wrote.
    let mine = d.join("mine");
    std::fs::create_dir(&mine).expect("mine/");
    std::fs::write(mine.join("notes.txt"), "mine").expect("write");
    refused(
        &sonocal(&["simulate", p(&mine), "--force"]),
        &["notes.txt", "not replaced, even with --force"],
    );
    assert_eq!(names(&mine), ["notes.txt"]);
    // convert into a folder follows the same rule.
    let mha = d.join("s.mha");
    ok(&sonocal(&["convert", p(&sim), p(&mha)]));
    refused(&sonocal(&["convert", p(&mha), p(&sim)]), &["pass --force"]);
    ok(&sonocal(&["convert", p(&mha), p(&sim), "--force"]));
    // An export: staged, so a second one with --force replaces the first whole (a
    // transform only the first wrote is gone), and a foreign file stops it.
    let ex = d.join("ex");
    let export = |force: bool| {
        let mut args = vec!["calibrate", p(&sim), "--backend", "cpu", "--export", p(&ex)];
        if force {
            args.push("--force");
        }
        sonocal(&args)
    };
    ok(&export(false));
    std::fs::write(ex.join("cycle9_phase99_curve1.tfm"), "old").expect("write");
    refused(&export(false), &["ex", "pass --force"]);
    ok(&export(true));
    let listed = names(&ex);
    assert!(
        !listed.iter().any(|n| n.starts_with("cycle9")),
        "{listed:?}"
    );
    assert!(listed.iter().any(|n| n == "theta.png"), "{listed:?}");
    std::fs::write(ex.join("notes.txt"), "mine").expect("write");
    refused(&export(true), &["notes.txt"]);
    assert!(ex.join("notes.txt").exists());
    let mut all = names(&d);
    all.retain(|n| n.starts_with('.'));
    assert!(all.is_empty(), "left beside the outputs: {all:?}");
}

/// `compare` and `bench` write their JSON only when asked: no file appears in the working
/// folder by default.
#[test]
fn no_output_file_unless_asked() {
    for cmd in ["compare", "bench"] {
        let o = sonocal(&[cmd, "--help"]);
        let help = String::from_utf8_lossy(&o.stdout);
        let line = help
            .lines()
            .find(|l| l.trim_start().starts_with("--json"))
            .unwrap_or_else(|| panic!("{cmd}: no --json in {help}"));
        assert!(!line.contains("default"), "{cmd}: {line}");
    }
}

/// SIGTERM during `simulate` removes the half-written folder: nothing at OUT, nothing
/// beside it.
#[test]
fn interrupted_simulate_leaves_nothing() {
    let d = scratch("interrupt");
    let out = d.join("big");
    let child = Command::new(env!("CARGO_BIN_EXE_sonocal"))
        .args(["simulate", p(&out), "--cycles", "40"])
        .env("XDG_RUNTIME_DIR", "/tmp")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn");
    let staging = d.join(format!(".big.tmp-{}", child.id()));
    let t = Instant::now();
    while !staging.join("frames").exists() {
        assert!(t.elapsed() < Duration::from_secs(60), "no staging folder");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(300));
    let killed = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .expect("kill");
    assert!(killed.success());
    let o = child.wait_with_output().expect("wait");
    refused(&o, &["interrupted"]);
    assert!(names(&d).is_empty(), "left: {:?}", names(&d));
}

/// What a killed writer left beside an output (its PID gone) is removed by the next
/// writer of that output; another live process's is not.
#[test]
fn stale_temporaries_of_dead_writers_are_swept() {
    let d = scratch("stale");
    std::fs::create_dir(d.join("ds")).expect("ds/");
    tiny_dataset(&d.join("ds"));
    let mut dead = Command::new("true").spawn().expect("spawn");
    let pid = dead.id();
    dead.wait().expect("wait");
    let live = std::process::id();
    for n in [
        format!(".c.mha.tmp-{pid}"),
        format!(".c.pixels.tmp-{pid}"),
        format!(".c.pixels.tmp-{live}x"),
    ] {
        std::fs::write(d.join(n), vec![0u8; 1000]).expect("write");
    }
    std::fs::create_dir(d.join(format!(".f.tmp-{pid}"))).expect("mkdir");
    let o = sonocal(&["convert", p(&d.join("ds")), p(&d.join("c.mha"))]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = sonocal(&["convert", p(&d.join("c.mha")), p(&d.join("f"))]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        names(&d),
        [
            format!(".c.pixels.tmp-{live}x"),
            "c.mha".into(),
            "ds".into(),
            "f".into()
        ]
    );
}

/// A folder output never holds an input nor lies inside an input folder, `--force` or
/// not: `--export DATA/frames` would have replaced the frames it calibrates.
#[test]
fn an_output_folder_never_holds_or_lies_inside_an_input() {
    let d = scratch("export-input");
    let data = d.join("data");
    std::fs::create_dir_all(&data).expect("data");
    tiny_dataset(&data);
    let frames_before = names(&data.join("frames"));
    for force in [false, true] {
        for (export, why) in [
            (data.join("frames"), "holds an input"),
            (data.clone(), "holds an input"),
            (d.to_path_buf(), "holds an input"),
            (data.join("results"), "inside the input folder"),
        ] {
            let mut args = Vec::new();
            if force {
                args.push("--force");
            }
            args.extend([
                "calibrate",
                p(&data),
                "--backend",
                "cpu",
                "--export",
                p(&export),
            ]);
            refused(&sonocal(&args), &[why]);
        }
    }
    assert_eq!(
        names(&data.join("frames")),
        frames_before,
        "the frames are intact"
    );
    assert!(!data.join("results").exists());
    // `convert` into a folder inside the dataset, the same.
    let o = sonocal(&["convert", p(&data), p(&data.join("copy"))]);
    refused(&o, &["inside the input folder"]);
}

/// Two outputs of one command on one path are refused before any work (the JSON would
/// be lost under the PNG), spelled the same or not; a file output inside a folder output
/// too (the folder is written whole, and was found not empty only after the work).
#[test]
fn two_outputs_never_share_a_path() {
    let d = scratch("same-output");
    let data = d.join("data");
    std::fs::create_dir_all(&data).expect("data");
    tiny_dataset(&data);
    let out = d.join("same.out");
    let dotted = format!("{}/./same.out", d.display());
    for (a, b) in [(p(&out), p(&out)), (p(&out), dotted.as_str())] {
        let o = sonocal(&[
            "calibrate",
            p(&data),
            "--backend",
            "cpu",
            "--json",
            a,
            "--figure",
            b,
        ]);
        refused(&o, &["--json", "--figure", "same file"]);
        assert!(!out.exists());
    }
    let cfg = common::plus_data("PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml");
    let cal = common::plus_data("fCal_Test_Calibration_3NWires.igs.mha");
    let val = common::plus_data("fCal_Test_Validation_3NWires.igs.mha");
    let o = sonocal(&[
        "nwire",
        "--config",
        p(&cfg),
        "--calibration",
        p(&cal),
        "--validation",
        p(&val),
        "--json",
        p(&out),
        "--itk",
        p(&out),
    ]);
    refused(&o, &["--json", "--itk", "same file"]);
    // --figure inside the --export folder: refused first, the folder left empty.
    let e = d.join("E");
    std::fs::create_dir(&e).expect("E");
    let o = sonocal(&[
        "calibrate",
        p(&data),
        "--backend",
        "cpu",
        "--export",
        p(&e),
        "--figure",
        p(&e.join("theta.png")),
    ]);
    refused(&o, &["--figure", "inside the output folder"]);
    assert!(names(&e).is_empty(), "{:?}", names(&e));
}

/// A `.mhd`'s pixel file follows the output policy like the header: an unrelated file of
/// its name is not replaced without `--force`, a link of its name never; and a header
/// replaced with `--force` takes its old pixel file with it (none left unreferenced).
#[test]
fn a_pixel_file_follows_the_output_policy() {
    let d = scratch("sidecar");
    let data = d.join("data");
    std::fs::create_dir_all(&data).expect("data");
    tiny_dataset(&data);
    let mhd = d.join("out.mhd");
    let raw = d.join("out.raw");
    std::fs::write(&raw, b"not yours").expect("raw");
    let o = sonocal(&["convert", p(&data), p(&mhd), "--uncompressed"]);
    refused(&o, &["out.raw", "--force"]);
    assert_eq!(std::fs::read(&raw).expect("raw"), b"not yours");
    assert!(!mhd.exists());
    // A link named out.zraw: not replaced, even with --force.
    let target = d.join("elsewhere.bin");
    std::fs::write(&target, b"keep").expect("target");
    std::os::unix::fs::symlink(&target, d.join("out.zraw")).expect("link");
    let o = sonocal(&["--force", "convert", p(&data), p(&mhd)]);
    refused(&o, &["out.zraw", "link"]);
    assert!(std::fs::symlink_metadata(d.join("out.zraw"))
        .expect("link")
        .file_type()
        .is_symlink());
    assert_eq!(std::fs::read(&target).expect("target"), b"keep");
    std::fs::remove_file(d.join("out.zraw")).expect("rm link");
    // Uncompressed with --force, then compressed with --force: out.raw goes with the
    // header it belonged to.
    ok(&sonocal(&[
        "--force",
        "convert",
        p(&data),
        p(&mhd),
        "--uncompressed",
    ]));
    assert!(raw.exists());
    ok(&sonocal(&["--force", "convert", p(&data), p(&mhd)]));
    assert!(d.join("out.zraw").exists());
    assert!(!raw.exists(), "the old pixel file is left unreferenced");
    ok(&sonocal(&["convert", p(&mhd), p(&d.join("back"))]));
}

/// Every input is checked before any work: a `--baseline` that never ends and a
/// `--reference` that blocks on open are refused at once, before the computation, and
/// nothing is written.
#[test]
fn inputs_are_checked_before_the_work() {
    let d = scratch("inputs-first");
    let cfg = common::plus_data("PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml");
    let cal = common::plus_data("fCal_Test_Calibration_3NWires.igs.mha");
    let val = common::plus_data("fCal_Test_Validation_3NWires.igs.mha");
    let out = d.join("n.json");
    let o = sonocal(&[
        "nwire",
        "--config",
        p(&cfg),
        "--calibration",
        p(&cal),
        "--validation",
        p(&val),
        "--json",
        p(&out),
        "--baseline",
        "/dev/zero",
    ]);
    let line = refused(&o, &["--baseline", "/dev/zero", "not a regular file"]);
    // Refused before the calibration: it prints nothing on stdout.
    assert!(o.stdout.is_empty(), "{line}");
    assert!(!out.exists());
    let fifo = d.join("ref.xml");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .expect("mkfifo")
        .success());
    let o = sonocal(&[
        "detect",
        p(&val),
        "--json",
        p(&out),
        "--reference",
        p(&fifo),
    ]);
    refused(&o, &["--reference", "not a regular file"]);
    assert!(!out.exists());
}
