//! Hostile inputs (issue #11): every reader takes regular files only, each up to a byte
//! limit stated in docs/formats.md; a decoder never allocates what a header claims before
//! checking it; a truth of the wrong shape is refused; an error never echoes a huge input.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::path::Path;
use std::process::Output;
use std::time::{Duration, Instant};

use common::{p, refused, scratch, sonocal, tiny_dataset};

/// Exit 1 within `within`, one `error:` line (at most `max_len` characters) holding
/// every needle.
fn refused_fast(run: impl FnOnce() -> Output, within: Duration, needles: &[&str]) -> String {
    let t = Instant::now();
    let o = run();
    assert!(t.elapsed() < within, "took {:?}", t.elapsed());
    common::refused(&o, needles)
}

fn calibrate(d: &Path) -> Output {
    sonocal(&["calibrate", p(d), "--backend", "cpu"])
}

fn mkfifo(path: &Path) {
    let ok = std::process::Command::new("mkfifo")
        .arg(path)
        .status()
        .expect("mkfifo");
    assert!(ok.success());
}

/// A table that is a link to `/dev/zero` (which never ends) or a FIFO (which blocks on
/// open) is refused at once, naming it; a table past its limit is refused before it is
/// read.
#[test]
fn tables_are_regular_files_within_their_limits() {
    let secs = Duration::from_secs(20);
    for (name, what) in [
        ("dataset.json", "a dataset.json"),
        ("poses.csv", "a poses.csv"),
        ("frames.csv", "a frames.csv"),
    ] {
        let d = scratch(&format!("zero-{name}"));
        tiny_dataset(&d);
        std::fs::remove_file(d.join(name)).expect("rm");
        std::os::unix::fs::symlink("/dev/zero", d.join(name)).expect("symlink");
        refused_fast(|| calibrate(&d), secs, &[name, "not a regular file", what]);
        std::fs::remove_file(d.join(name)).expect("rm");
        mkfifo(&d.join(name));
        refused_fast(|| calibrate(&d), secs, &[name, "not a regular file"]);
    }
    let d = scratch("big-json");
    tiny_dataset(&d);
    let mut text = std::fs::read_to_string(d.join("dataset.json")).expect("read");
    text.push_str(&" ".repeat(2 << 20));
    std::fs::write(d.join("dataset.json"), text).expect("write");
    refused_fast(|| calibrate(&d), secs, &["dataset.json", "at most 1 MiB"]);
    // A PLUS configuration is read the same way.
    let fifo = d.join("config.xml");
    mkfifo(&fifo);
    refused_fast(
        || {
            sonocal(&[
                "detect",
                p(&common::plus_data("fCal_Test_Validation_3NWires.igs.mha")),
                "--json",
                p(&d.join("o.json")),
                "--config",
                p(&fifo),
            ])
        },
        secs,
        &["config.xml", "not a regular file"],
    );
    // A sequence file too (opening a FIFO would block).
    let meta = scratch("fifo-meta");
    tiny_dataset(&meta);
    let seq = d.join("s.mha");
    mkfifo(&seq);
    refused_fast(
        || sonocal(&["calibrate", p(&seq), "--meta", p(&meta)]),
        secs,
        &["s.mha", "not a regular file"],
    );
}

/// A frame that is a device, a pipe or a folder is called what it is, not "does not
/// exist".
#[test]
fn a_frame_that_is_not_a_file_says_so() {
    let d = scratch("frame-fifo");
    tiny_dataset(&d);
    std::fs::remove_file(d.join("frames/s1_1.png")).expect("rm");
    mkfifo(&d.join("frames/s1_1.png"));
    refused_fast(
        || calibrate(&d),
        Duration::from_secs(20),
        &["frames.csv line 3", "s1_1.png", "not a regular file"],
    );
}

/// A PNG whose header claims 30000×30000 (875 KB on disk, 900 MB decoded) is refused by
/// `orb` before its pixels are allocated.
#[test]
fn orb_refuses_a_png_bomb_before_decoding() {
    let d = scratch("bomb");
    let path = d.join("bomb.png");
    // A valid header and one IDAT of a few compressed rows: enough for any decoder to
    // learn the size, nowhere near the pixels it claims.
    {
        let f = std::fs::File::create(&path).expect("create");
        let mut e = png::Encoder::new(f, 30_000, 30_000);
        e.set_color(png::ColorType::Grayscale);
        e.set_depth(png::BitDepth::Eight);
        let mut w = e.write_header().expect("header");
        let mut s = w.stream_writer_with_size(1 << 16).expect("stream");
        use std::io::Write;
        let row = vec![0u8; 30_000];
        for _ in 0..4 {
            let _ = s.write_all(&row);
        }
        drop(s);
    }
    let line = refused_fast(
        || sonocal(&["orb", p(&path), "--json", p(&d.join("o.json"))]),
        Duration::from_secs(10),
        &["bomb.png", "30000×30000", "16384"],
    );
    assert!(!d.join("o.json").exists(), "{line}");
}

/// A sequence header of millions of short lines (each kept parsed) is refused by count.
#[test]
fn a_header_of_countless_short_lines_is_refused() {
    let d = scratch("lines");
    let path = d.join("many.mha");
    let mut text = String::from("ObjectType = Image\nNDims = 3\n");
    text.reserve(8 << 20);
    for _ in 0..2_100_000 {
        text.push_str("a=\n");
    }
    std::fs::write(&path, text).expect("write");
    refused_fast(
        || sonocal(&["detect", p(&path), "--json", p(&d.join("o.json"))]),
        Duration::from_secs(30),
        &["many.mha", "more than 2000000 lines"],
    );
}

/// A `truth.json` that does not fit its dataset is refused, naming what is wrong; it was
/// accepted before and every "error against truth" came from it.
#[test]
fn truth_of_the_wrong_shape_is_refused() {
    let d = scratch("truth-shape");
    let sim = d.join("sim");
    common::simulated(&sim);
    let good: serde_json::Value = common::json(&sim.join("truth.json"));
    type Break = Box<dyn Fn(&mut serde_json::Value)>;
    let cases: Vec<(&str, Break)> = vec![
        (
            "no entry for sequence 2 frame 89",
            Box::new(|t| {
                t["markers_px"]["2"].as_array_mut().expect("array").pop();
            }),
        ),
        (
            "has 3 markers; dataset.json has 4",
            Box::new(|t| {
                t["markers_px"]["1"][3].as_array_mut().expect("array").pop();
            }),
        ),
        (
            "only \"1\" and \"2\"",
            Box::new(|t| t["markers_px"]["3"] = serde_json::json!([])),
        ),
        (
            "appears twice",
            Box::new(|t| {
                let first = t["phases"][0].clone();
                t["phases"].as_array_mut().expect("array").push(first);
            }),
        ),
        (
            "a cycle has 90 phases",
            Box::new(|t| t["phases"][0]["phase"] = serde_json::json!(90)),
        ),
    ];
    for (needle, break_it) in cases {
        let mut t = good.clone();
        break_it(&mut t);
        std::fs::write(sim.join("truth.json"), t.to_string()).expect("write");
        refused_fast(
            || calibrate(&sim),
            Duration::from_secs(30),
            &["truth.json", needle],
        );
    }
}

/// An input's huge field is cut in the message (it was echoed whole: 10 MB on stderr).
#[test]
fn huge_fields_are_cut_in_messages() {
    let d = scratch("huge-field");
    tiny_dataset(&d);
    let text = std::fs::read_to_string(d.join("dataset.json")).expect("read");
    let v: serde_json::Value = serde_json::from_str(&text).expect("json");
    let mut v = v;
    v["fps"] = serde_json::json!("9".repeat(500_000));
    std::fs::write(d.join("dataset.json"), v.to_string()).expect("write");
    let line = refused_fast(|| calibrate(&d), Duration::from_secs(20), &["dataset.json"]);
    assert!(
        line.chars().count() < 500,
        "{} characters",
        line.chars().count()
    );
    // frames.csv: a 300 000-character file field.
    let d = scratch("huge-csv");
    tiny_dataset(&d);
    let frames = std::fs::read_to_string(d.join("frames.csv")).expect("read");
    let long = format!("1,0,0.1,{}\n", "x/".repeat(150_000));
    let mut lines: Vec<&str> = frames.lines().collect();
    lines[1] = long.trim_end();
    std::fs::write(d.join("frames.csv"), lines.join("\n") + "\n").expect("write");
    let line = refused_fast(
        || calibrate(&d),
        Duration::from_secs(20),
        &["frames.csv line 2"],
    );
    assert!(
        line.chars().count() < 500,
        "{} characters",
        line.chars().count()
    );
}

/// Frames in the formats scanners export are read by rule (docs/formats.md): TIFF and BMP
/// give the PNG's pixels, grey stored as RGB is that grey, JPEG close to it; true colour,
/// transparency and 16-bit samples are refused with the reason. Written with the `image`
/// crate's encoders, read through sonocal's decoder.
#[test]
fn frame_formats_are_read_by_rule() {
    use image::{ImageFormat, Luma, Rgb, Rgba};
    let d = scratch("formats");
    let (w, h) = (64u32, 48u32);
    let grey = image::ImageBuffer::from_fn(w, h, |x, y| Luma([((x * 3 + y * 5) % 251) as u8]));
    let want: Vec<u8> = grey.as_raw().clone();
    let read = |name: &str| sonocal::io::png::read_gray8(&d.join(name));
    for (name, fmt) in [("g.tif", ImageFormat::Tiff), ("g.bmp", ImageFormat::Bmp)] {
        grey.save_with_format(d.join(name), fmt).expect("write");
        assert_eq!(read(name).expect(name).data, want, "{name}");
    }
    // Grey stored as RGB (a scanner's export) is that grey.
    let rgb = image::ImageBuffer::from_fn(w, h, |x, y| {
        let v = grey.get_pixel(x, y)[0];
        Rgb([v, v, v])
    });
    rgb.save_with_format(d.join("rgb.png"), ImageFormat::Png)
        .expect("write");
    assert_eq!(read("rgb.png").expect("rgb").data, want);
    // Named .png but a TIFF: told by content.
    std::fs::copy(d.join("g.tif"), d.join("tiff-named.png")).expect("copy");
    assert_eq!(read("tiff-named.png").expect("by content").data, want);
    // JPEG: lossy, close.
    let mut jpeg = std::fs::File::create(d.join("g.jpg")).expect("create");
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 100)
        .encode_image(&grey)
        .expect("jpeg");
    drop(jpeg);
    let j = read("g.jpg").expect("jpeg");
    let worst = j
        .data
        .iter()
        .zip(&want)
        .map(|(a, b)| (*a as i32 - *b as i32).abs())
        .max()
        .expect("pixels");
    assert!(worst <= 8, "JPEG off by {worst}");
    // Refused, with the reason.
    let mut colour = rgb.clone();
    colour.put_pixel(5, 7, Rgb([200, 10, 10]));
    colour.save(d.join("colour.png")).expect("write");
    let e = read("colour.png").expect_err("colour").to_string();
    assert!(e.contains("colour: pixel (5, 7)"), "{e}");
    let mut clear = image::ImageBuffer::from_pixel(w, h, Rgba([9u8, 9, 9, 255]));
    clear.put_pixel(1, 2, Rgba([9, 9, 9, 0]));
    clear.save(d.join("alpha.png")).expect("write");
    let e = read("alpha.png").expect_err("alpha").to_string();
    assert!(e.contains("transparent at pixel (1, 2)"), "{e}");
    let deep: image::ImageBuffer<Luma<u16>, Vec<u16>> =
        image::ImageBuffer::from_pixel(w, h, Luma([4000u16]));
    deep.save_with_format(d.join("deep.tif"), ImageFormat::Tiff)
        .expect("write");
    let e = read("deep.tif").expect_err("16-bit").to_string();
    assert!(e.contains("16 bits") && e.contains("8-bit grey"), "{e}");
    std::fs::write(d.join("text.png"), "not an image at all").expect("write");
    let e = read("text.png").expect_err("text").to_string();
    assert!(e.contains("not an image sonocal reads"), "{e}");
}

/// Inputs at the edge of what is accepted: each is refused with one line, or calibrated
/// with a result that validates against the schema (no `null` where a number belongs, no
/// exit 0 with a non-finite answer) — exit 3 when its verdict is `fail`.
#[test]
fn edge_cases_are_refused_or_give_a_valid_result() {
    let d = scratch("edges");
    let base = d.join("base");
    common::simulated_with(&base, &["--cycles", "2"]);
    type Edit = Box<dyn Fn(&mut serde_json::Value)>;
    let cases: Vec<(&str, Edit)> = vec![
        (
            "bracket at the coordinate bound",
            Box::new(|m| m["bracket_origin_in_tracker_mm"] = serde_json::json!([1e5, -1e5, 1e5])),
        ),
        (
            "bracket past the bound (refused: must be within ±100000)",
            Box::new(|m| m["bracket_origin_in_tracker_mm"] = serde_json::json!([1e308, 0, 0])),
        ),
        (
            "breast far from the bracket",
            Box::new(|m| {
                m["bracket_to_breast_translation_mm"] = serde_json::json!([9e4, -9e4, 9e4])
            }),
        ),
        (
            "tiny pixels (refused: the detector sees balls of 0.5 to 128 px)",
            Box::new(|m| m["image"]["mm_per_px"] = serde_json::json!([1e-6, 1e-6])),
        ),
        (
            "origin far outside the image",
            Box::new(|m| m["image"]["origin_px"] = serde_json::json!([-9e4, 9e4])),
        ),
        (
            "all markers at one point (refused: markers 1 and 2 are 0.000 mm apart)",
            Box::new(|m| {
                for c in ["c1", "c2"] {
                    for k in m["markers_mm"][c].as_array_mut().expect("markers") {
                        *k = serde_json::json!([1.0, 2.0, 3.0]);
                    }
                }
            }),
        ),
    ];
    let meta_text = std::fs::read_to_string(base.join("dataset.json")).expect("meta");
    for (name, edit) in cases {
        let mut m: serde_json::Value = serde_json::from_str(&meta_text).expect("json");
        edit(&mut m);
        std::fs::write(base.join("dataset.json"), m.to_string()).expect("write");
        let out = d.join("r.json");
        let _ = std::fs::remove_file(&out);
        let o = sonocal(&["calibrate", p(&base), "--backend", "cpu", "--json", p(&out)]);
        let stderr = String::from_utf8_lossy(&o.stderr);
        match o.status.code() {
            Some(0) => {
                assert!(!name.contains("(refused"), "{name}: accepted");
                common::validate(&common::json(&out))
            }
            // Calibrated, and judged not usable (a geometry that does not fit the frames):
            // the result is written and says so.
            Some(3) => {
                assert!(!name.contains("(refused"), "{name}: accepted");
                let v = common::json(&out);
                common::validate(&v);
                assert_eq!(v["verdict"]["status"], "fail", "{name}: {}", v["verdict"]);
            }
            Some(1) => {
                let errors = stderr.lines().filter(|l| l.starts_with("error")).count();
                assert_eq!(errors, 1, "{name}: {stderr}");
                assert!(!out.exists(), "{name}: refused but wrote a result");
                if let Some(why) = name.split("(refused: ").nth(1) {
                    assert!(
                        stderr.contains(why.trim_end_matches(')')),
                        "{name}: {stderr}"
                    );
                }
            }
            c => panic!("{name}: exit {c:?}: {stderr}"),
        }
        eprintln!("{name}: exit {:?}", o.status.code());
    }
}

/// A few kilobytes of baseline JPEG whose frame header claims 16384 × 16384 (inside the
/// side limit) are refused before decoding, by the pixel budget: nothing is allocated
/// for them (it decoded to 256 MiB and took ORB past 4 GB).
#[test]
fn an_image_past_the_pixel_budget_is_refused_before_decoding() {
    let d = scratch("jpeg-bomb");
    let small = image::GrayImage::from_fn(16, 16, |x, y| image::Luma([((x * 16 + y) % 256) as u8]));
    let mut bytes = Vec::new();
    small
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Jpeg,
        )
        .expect("jpeg");
    // The baseline frame header (FF C0): length, precision, then height and width.
    let sof = bytes
        .windows(2)
        .position(|w| w == [0xFF, 0xC0])
        .expect("SOF0");
    bytes[sof + 5..sof + 9].copy_from_slice(&[0x40, 0x00, 0x40, 0x00]);
    let jpg = d.join("bomb.jpg");
    std::fs::write(&jpg, &bytes).expect("write");
    let out = d.join("o.json");
    let line = refused_fast(
        || sonocal(&["orb", p(&jpg), "--json", p(&out), "--backend", "cpu"]),
        Duration::from_secs(20),
        &["bomb.jpg", "16384×16384", "Mi pixels"],
    );
    assert!(!out.exists(), "{line}");
}

/// dataset.json's errors name the field that is wrong, whatever the file's layout (a
/// one-line file named `format` for every one of these).
#[test]
fn dataset_json_errors_name_the_field() {
    let d = scratch("field-names");
    tiny_dataset(&d);
    let text = std::fs::read_to_string(d.join("dataset.json")).expect("meta");
    let base: serde_json::Value = serde_json::from_str(&text).expect("json");
    type Edit<'a> = &'a dyn Fn(&mut serde_json::Value);
    let cases: [(&str, Edit); 4] = [
        ("frames_per_cycle", &|m| {
            m["frames_per_cycle"] = serde_json::json!(1e30)
        }),
        ("image.width", &|m| {
            m["image"]["width"] = serde_json::json!(-640)
        }),
        ("image.mm_per_px", &|m| {
            m["image"]["mm_per_px"] = serde_json::json!([0.1])
        }),
        ("fps", &|m| m["fps"] = serde_json::json!("NaN")),
    ];
    for (field, edit) in cases {
        let mut m = base.clone();
        edit(&mut m);
        // One line, as a script's json.dump writes it; NaN bare, as Python writes it.
        let one_line = m.to_string().replace("\"NaN\"", "NaN");
        std::fs::write(d.join("dataset.json"), one_line).expect("write");
        refused(&calibrate(&d), &[&format!("field `{field}`")]);
    }
}

/// `simulate` refuses, as bad usage (exit 2) and before writing anything, a rig whose
/// dataset `calibrate` would refuse; numbers out of range elsewhere are exit 2 too.
#[test]
fn a_simulated_rig_calibrate_would_refuse_is_not_written() {
    let d = scratch("sim-bounds");
    let out = d.join("ds");
    for args in [
        vec!["--ball-radius", "10"],
        vec!["--ball-radius", "0.0001"],
        vec!["--nominal-radius", "1e-300"],
        vec!["--echo", "pulse,mhz=1e9"],
    ] {
        let mut all = vec!["simulate", p(&out), "--cycles", "1"];
        all.extend(&args);
        let o = sonocal(&all);
        assert_eq!(
            o.status.code(),
            Some(2),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(!out.exists(), "{args:?}: written");
    }
    tiny_dataset(&d);
    for args in [
        vec!["serve", p(&d), "--igtl-listen", "70000"],
        vec!["igtl-acquire", p(&d), "--connect", "127.0.0.1:99999"],
        vec!["igtl-acquire", p(&d), "--connect", ""],
        vec!["igtl-acquire", p(&d), "--connect", "localhost"],
        vec![
            "igtl-acquire",
            p(&d),
            "--connect",
            "127.0.0.1:18944",
            "--image-device",
            "abcdefghijklmnopqrstuvwxyz",
        ],
    ] {
        let t = Instant::now();
        let o = sonocal(&args);
        assert_eq!(
            o.status.code(),
            Some(2),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(t.elapsed() < Duration::from_secs(20), "{args:?}");
    }
}

/// A `.mhd`'s pixel file is held to frames.csv's containment rule: a path elsewhere, a
/// `..` or a link leading out of the header's folder is refused, naming the field; and a
/// frame whose probe transform is marked INVALID is never used, whichever field carries
/// its pose.
#[test]
fn a_pixel_file_stays_beside_its_header_and_invalid_poses_are_not_used() {
    let d = scratch("element-data-file");
    let data = d.join("data");
    std::fs::create_dir_all(&data).expect("data");
    tiny_dataset(&data);
    let mhd = d.join("x.mhd");
    common::ok(&sonocal(&["convert", p(&data), p(&mhd), "--uncompressed"]));
    let header = std::fs::read_to_string(&mhd).expect("header");
    let outside = scratch("element-data-file-outside");
    std::fs::rename(d.join("x.raw"), outside.join("x.raw")).expect("move");
    std::os::unix::fs::symlink(outside.join("x.raw"), d.join("x.raw")).expect("link");
    std::fs::create_dir_all(d.join("sub")).expect("sub");
    for name in ["/etc/passwd", "../x.raw", "sub/../x.raw", "x.raw"] {
        std::fs::write(
            &mhd,
            header.replace(
                "ElementDataFile = x.raw",
                &format!("ElementDataFile = {name}"),
            ),
        )
        .expect("write");
        let o = sonocal(&["convert", p(&mhd), p(&d.join("back"))]);
        refused(&o, &["ElementDataFile"]);
        assert!(!d.join("back").exists());
    }
    // INVALID on every frame, with sonocal's own pose field present: no usable frame.
    let mha = d.join("x.igs.mha");
    common::ok(&sonocal(&["convert", p(&data), p(&mha)]));
    let bytes = std::fs::read(&mha).expect("mha");
    let at = bytes
        .windows(18)
        .position(|w| w == b"ElementDataFile = ")
        .expect("header end");
    let head = String::from_utf8(bytes[..at].to_vec()).expect("text");
    assert!(head.contains("SonocalProbeToTrackerPose"));
    let head = head.replace(
        "ProbeToTrackerTransformStatus = OK",
        "ProbeToTrackerTransformStatus = INVALID",
    );
    let mut edited = head.into_bytes();
    edited.extend_from_slice(&bytes[at..]);
    std::fs::write(&mha, edited).expect("write");
    refused(
        &sonocal(&["calibrate", p(&mha), "--backend", "cpu"]),
        &["no usable frame"],
    );
}

/// A tracker translation beyond ±100 m is refused as a poses.csv row (it calibrated into
/// overflow), naming the line.
#[test]
fn an_absurd_tracker_translation_is_refused() {
    let d = scratch("far-poses");
    tiny_dataset(&d);
    let text = std::fs::read_to_string(d.join("poses.csv")).expect("poses");
    let edited = text.replacen("224.74,", "2.2474e302,", 1);
    std::fs::write(d.join("poses.csv"), edited).expect("write");
    refused(&calibrate(&d), &["poses.csv line 2", "translation", "e302"]);
}

/// A huge number in an input is shown in exponent form in the error (1e308 was printed as
/// a 309-digit decimal).
#[test]
fn huge_numbers_are_shown_short() {
    let d = scratch("huge-number");
    tiny_dataset(&d);
    let text = std::fs::read_to_string(d.join("frames.csv")).expect("frames");
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    // The last frame of sequence 1 at t = 1e308 s: no tracker sample within reach.
    let mut cells: Vec<&str> = lines[2].split(',').collect();
    cells[2] = "1e308";
    lines[2] = cells.join(",");
    std::fs::write(d.join("frames.csv"), lines.join("\n") + "\n").expect("write");
    let line = refused(&calibrate(&d), &["timestamp_s", "1e308"]);
    assert!(line.len() < 400, "{line}");
}
