//! PLUS / MetaImage sequence files: the real PLUS recordings read, round trips through
//! the writer (.mha and .mhd, compressed or not), and bad input — a truncated file, a
//! header whose sizes disagree with its data, a stream that does not inflate, a
//! transform with 15 numbers, a frame marked INVALID — each a clear error naming the
//! frame or field, or a counted skip. The reader is fuzzed over mutated headers
//! (proptest), and the corpus in tests/data/mha_corpus is replayed every run.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::path::Path;

use common::{plus_data, scratch};

use proptest::prelude::*;
use sonocal::io::mha::{read_header, SequenceReader, SequenceWriter};
use sonocal::{GrayImage, GrayView};

fn frame(w: usize, h: usize, k: usize) -> GrayImage {
    let data = (0..w * h).map(|i| ((i * 7 + k * 13) % 251) as u8).collect();
    GrayImage::from_vec(w, h, data).unwrap()
}

fn transform(k: usize) -> String {
    let mut v = [0.0f64; 16];
    for (i, x) in v.iter_mut().enumerate() {
        *x = (i as f64) * 0.5 + k as f64 * 0.125;
    }
    v.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(" ")
}

/// A small sequence file with `n` frames; returns the frames written.
fn write_small(path: &Path, n: usize, compressed: bool) -> Vec<GrayImage> {
    let (w, h) = (13, 7);
    let mut wr = SequenceWriter::create(
        path,
        w,
        h,
        compressed,
        vec![("UltrasoundImageOrientation".into(), "MF".into())],
    )
    .unwrap();
    let mut out = Vec::new();
    for k in 0..n {
        let img = frame(w, h, k);
        wr.write_frame(
            GrayView::from(&img),
            vec![
                ("ProbeToTrackerTransform".into(), transform(k)),
                ("ProbeToTrackerTransformStatus".into(), "OK".into()),
                ("Timestamp".into(), format!("{}", 10.0 + k as f64 * 0.1)),
                ("ImageStatus".into(), "OK".into()),
            ],
        )
        .unwrap();
        out.push(img);
    }
    wr.finish().unwrap();
    out
}

fn read_all(path: &Path) -> sonocal::Result<Vec<sonocal::io::mha::SequenceFrame>> {
    SequenceReader::open(path)?.collect()
}

fn err_of(path: &Path) -> String {
    match read_all(path) {
        Ok(f) => panic!(
            "{}: read {} frames, an error expected",
            path.display(),
            f.len()
        ),
        Err(e) => e.to_string(),
    }
}

#[test]
fn plus_recordings_are_read_whole() {
    for (name, frames) in [
        ("fCal_Test_Calibration_3NWires.igs.mha", 188),
        ("fCal_Test_Validation_3NWires.igs.mha", 94),
    ] {
        let path = plus_data(name);
        let h = read_header(&path).unwrap();
        assert_eq!((h.width, h.height, h.frames), (820, 616, frames), "{name}");
        assert!(h.compressed);
        assert_eq!(h.orientation.as_deref(), Some("MFA"));
        let all = read_all(&path).unwrap();
        assert_eq!(all.len(), frames);
        for f in &all {
            assert!(f.info.image_ok);
            let t = f.info.transform("ProbeToTracker").expect("probe");
            assert!(t.ok);
            // A rigid transform: the rotation part is orthonormal.
            let m = t.to_matrix();
            let r = m.fixed_view::<3, 3>(0, 0);
            assert!((r * r.transpose() - nalgebra::Matrix3::identity()).norm() < 1e-3);
            assert!(f.info.timestamp_s.is_some());
            assert!(f.image.data.iter().any(|&v| v > 200), "bright wire dots");
        }
        // Timestamps increase.
        assert!(all
            .windows(2)
            .all(|w| w[1].info.timestamp_s > w[0].info.timestamp_s));
    }
    // The first frame's transform as printed in the header.
    let h = read_header(&plus_data("fCal_Test_Calibration_3NWires.igs.mha")).unwrap();
    let t = h.frame_info[0].transform("ProbeToTracker").unwrap();
    assert_eq!(t.matrix[3], 264.765);
    assert_eq!(t.matrix[15], 1.0);
}

#[test]
fn written_files_read_back_identically() {
    let d = scratch("roundtrip");
    for (name, compressed) in [
        ("a.mha", true),
        ("b.mha", false),
        ("c.mhd", false),
        ("d.mhd", true),
    ] {
        let p = d.join(name);
        let frames = write_small(&p, 5, compressed);
        let back = read_all(&p).unwrap();
        assert_eq!(back.len(), 5, "{name}");
        for (k, (a, b)) in frames.iter().zip(&back).enumerate() {
            assert_eq!(a, &b.image, "{name} frame {k}");
            assert_eq!(b.info.timestamp_s, Some(10.0 + k as f64 * 0.1));
            let m = b.info.transform("ProbeToTracker").unwrap();
            assert_eq!(m.matrix[1], 0.5 + k as f64 * 0.125);
        }
        let h = read_header(&p).unwrap();
        assert_eq!(h.get("UltrasoundImageOrientation"), Some("MF"));
        assert_eq!(h.compressed, compressed);
    }
    assert!(d.join("c.raw").exists() && d.join("d.zraw").exists());
    // No temporary file is left beside them.
    let names: Vec<String> = std::fs::read_dir(&d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.starts_with('.')), "{names:?}");
}

/// The file's bytes with the header replaced by `edit(header)`.
fn with_header(src: &Path, dst: &Path, edit: impl Fn(&str) -> String) {
    let bytes = std::fs::read(src).unwrap();
    let end = find(&bytes, b"ElementDataFile = LOCAL\n").unwrap() + 24;
    let header = std::str::from_utf8(&bytes[..end]).unwrap();
    let mut out = edit(header).into_bytes();
    out.extend_from_slice(&bytes[end..]);
    std::fs::write(dst, out).unwrap();
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

#[test]
fn bad_files_are_clear_errors() {
    let d = scratch("bad");
    let good = d.join("good.mha");
    write_small(&good, 4, true);
    let raw = d.join("raw.mha");
    write_small(&raw, 4, false);
    let bytes = std::fs::read(&good).unwrap();
    let data_at = find(&bytes, b"ElementDataFile = LOCAL\n").unwrap() + 24;

    // Truncated: the compressed stream stops short (CompressedDataSize then disagrees).
    let t = d.join("truncated.mha");
    std::fs::write(&t, &bytes[..data_at + (bytes.len() - data_at) / 2]).unwrap();
    let e = err_of(&t);
    assert!(
        e.contains("truncated.mha") && e.contains("CompressedDataSize"),
        "{e}"
    );
    // Truncated, and the size key removed: found while inflating, naming the frame.
    let t2 = d.join("truncated2.mha");
    with_header(&t, &t2, |h| {
        h.lines()
            .filter(|l| !l.starts_with("CompressedDataSize"))
            .map(|l| format!("{l}\n"))
            .collect()
    });
    let e = err_of(&t2);
    assert!(e.contains("frame ") && e.contains("truncated"), "{e}");

    // Uncompressed data shorter / longer than DimSize says.
    let rb = std::fs::read(&raw).unwrap();
    let short = d.join("short.mha");
    std::fs::write(&short, &rb[..rb.len() - 10]).unwrap();
    let e = err_of(&short);
    assert!(e.contains("13×7×4") && e.contains("truncated"), "{e}");
    let long = d.join("long.mha");
    let mut lb = rb.clone();
    lb.extend_from_slice(&[0; 91]);
    std::fs::write(&long, lb).unwrap();
    assert!(err_of(&long).contains("disagrees with its data"));
    // DimSize claims more frames than the compressed stream holds, or fewer.
    let more = d.join("more.mha");
    with_header(&good, &more, |h| {
        h.replace("DimSize = 13 7 4", "DimSize = 13 7 5")
    });
    let e = err_of(&more);
    assert!(e.contains("frame 4 of 5") && e.contains("truncated"), "{e}");
    let fewer = d.join("fewer.mha");
    with_header(&good, &fewer, |h| {
        h.replace("DimSize = 13 7 4", "DimSize = 13 7 3")
    });
    assert!(err_of(&fewer)
        .contains("Seq_Frame0003_ProbeToTrackerTransform: frame 3 but DimSize has 3 frames"));
    let fewer2 = d.join("fewer2.mha");
    with_header(&fewer, &fewer2, |h| {
        h.lines()
            .filter(|l| !l.starts_with("Seq_Frame0003"))
            .map(|l| format!("{l}\n"))
            .collect()
    });
    assert!(err_of(&fewer2).contains("more than DimSize's 3 frames"));

    // A compressed stream that does not inflate.
    let garbled = d.join("garbled.mha");
    let mut gb = bytes.clone();
    for b in &mut gb[data_at..data_at + 8] {
        *b ^= 0x5a;
    }
    std::fs::write(&garbled, gb).unwrap();
    let e = err_of(&garbled);
    assert!(
        e.contains("does not inflate") && e.contains("frame 0"),
        "{e}"
    );

    // A transform with 15 numbers: the header is refused, naming the frame and field.
    let fifteen = d.join("fifteen.mha");
    with_header(&good, &fifteen, |h| {
        h.replace(
            &format!("Seq_Frame0002_ProbeToTrackerTransform = {}", transform(2)),
            &format!(
                "Seq_Frame0002_ProbeToTrackerTransform = {}",
                transform(2).rsplit_once(' ').unwrap().0
            ),
        )
    });
    let e = read_header(&fifteen).unwrap_err().to_string();
    assert!(
        e.contains("frame 2") && e.contains("ProbeToTrackerTransform") && e.contains("15 numbers"),
        "{e}"
    );

    // Not 8-bit; a frame field beyond DimSize; a missing DimSize; not MetaImage at all.
    for (name, edit, want) in [
        ("short16.mha", ("MET_UCHAR", "MET_SHORT"), "only 8-bit"),
        (
            "beyond.mha",
            ("Seq_Frame0003_Timestamp", "Seq_Frame0009_Timestamp"),
            "frame 9 but DimSize has 4",
        ),
        (
            "nodims.mha",
            ("DimSize = 13 7 4", "Dims = 13 7 4"),
            "no DimSize",
        ),
    ] {
        let p = d.join(name);
        with_header(&good, &p, |h| h.replace(edit.0, edit.1));
        let e = read_header(&p).unwrap_err().to_string();
        assert!(e.contains(name) && e.contains(want), "{name}: {e}");
    }
    let junk = d.join("junk.mha");
    std::fs::write(&junk, b"\x89PNG\r\n\x1a\n not a header").unwrap();
    assert!(read_header(&junk).is_err());
}

#[test]
fn invalid_frames_and_transforms_are_marked() {
    let d = scratch("invalid");
    let good = d.join("good.mha");
    write_small(&good, 4, true);
    let p = d.join("marked.mha");
    with_header(&good, &p, |h| {
        h.replace(
            "Seq_Frame0001_ImageStatus = OK",
            "Seq_Frame0001_ImageStatus = INVALID",
        )
        .replace(
            "Seq_Frame0002_ProbeToTrackerTransformStatus = OK",
            "Seq_Frame0002_ProbeToTrackerTransformStatus = INVALID",
        )
    });
    let all = read_all(&p).unwrap();
    let ok: Vec<bool> = all.iter().map(|f| f.info.image_ok).collect();
    assert_eq!(ok, [true, false, true, true]);
    let t: Vec<bool> = all
        .iter()
        .map(|f| f.info.transform("ProbeToTracker").unwrap().ok)
        .collect();
    assert_eq!(t, [true, true, false, true]);
    // A status that is neither.
    let q = d.join("maybe.mha");
    with_header(&good, &q, |h| {
        h.replace(
            "Seq_Frame0001_ImageStatus = OK",
            "Seq_Frame0001_ImageStatus = MAYBE",
        )
    });
    let e = read_header(&q).unwrap_err().to_string();
    assert!(e.contains("frame 1") && e.contains("ImageStatus"), "{e}");
}

/// Replays every file in tests/data/mha_corpus (kept bad inputs: truncated, garbled,
/// lying sizes, a 15-number transform, 16-bit, RGB, a 10¹² frame DimSize over a few
/// hundred bytes, …): each is refused with an error naming it, without panicking or
/// reserving memory for what the header claims; `marked.mha` (INVALID frame and
/// transform statuses) is valid and reads whole.
#[test]
fn corpus_is_refused_cleanly() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/mha_corpus");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        match (name.as_str(), read_all(&p)) {
            ("marked.mha", r) => assert_eq!(r.unwrap().len(), 4),
            (_, Ok(f)) => panic!("{name}: read {} frames, refused expected", f.len()),
            (_, Err(e)) => assert!(e.to_string().contains(&name), "{name}: {e}"),
        }
        n += 1;
    }
    assert!(n >= 15, "corpus has {n} files");
}

/// A header line mutated: replaced, removed, duplicated or its value garbled.
#[derive(Debug, Clone)]
enum Mutation {
    Drop(usize),
    Duplicate(usize),
    Value(usize, String),
    Bytes(usize, u8),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (0usize..64).prop_map(Mutation::Drop),
        (0usize..64).prop_map(Mutation::Duplicate),
        (
            0usize..64,
            prop_oneof![
                Just(String::new()),
                Just("-1".to_string()),
                Just("99999999999999999999".to_string()),
                Just("True".to_string()),
                Just("13 7".to_string()),
                Just("0 0 0".to_string()),
                Just("NaN".to_string()),
                Just("1 2 3 4 5 6 7 8 9 10 11 12 13 14 15".to_string()),
                "[ -~]{0,24}",
            ]
        )
            .prop_map(|(i, v)| Mutation::Value(i, v)),
        (0usize..4096, any::<u8>()).prop_map(|(i, b)| Mutation::Bytes(i, b)),
    ]
}

fn mutate(bytes: &[u8], m: &Mutation) -> Vec<u8> {
    let Some(end) = find(bytes, b"ElementDataFile = LOCAL\n") else {
        return bytes.to_vec();
    };
    let Ok(header) = std::str::from_utf8(&bytes[..end]) else {
        return bytes.to_vec();
    };
    let mut lines: Vec<String> = header.lines().map(str::to_string).collect();
    let mut data = bytes[end..].to_vec();
    match m {
        Mutation::Drop(i) => {
            let i = i % lines.len();
            lines.remove(i);
        }
        Mutation::Duplicate(i) => {
            let i = i % lines.len();
            let l = lines[i].clone();
            lines.insert(i, l);
        }
        Mutation::Value(i, v) => {
            let i = i % lines.len();
            if let Some((k, _)) = lines[i].split_once('=') {
                lines[i] = format!("{k}= {v}");
            }
        }
        Mutation::Bytes(i, b) => {
            // In the pixel data, after the ElementDataFile line.
            let i = 24 + i % (data.len() - 24).max(1);
            if let Some(d) = data.get_mut(i) {
                *d = *b;
            }
        }
    }
    let mut out = lines.join("\n").into_bytes();
    out.push(b'\n');
    out.extend(data);
    out
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// Any mutated header (or a flipped byte) is refused with an error or read; the
    /// reader never panics and never returns a frame of the wrong size.
    #[test]
    fn mutated_headers_never_panic(ms in proptest::collection::vec(mutation(), 1..4), compressed in any::<bool>()) {
        let d = scratch("fuzz");
        let src = d.join(if compressed { "src-z.mha" } else { "src.mha" });
        if !src.exists() {
            write_small(&src, 3, compressed);
        }
        let mut bytes = std::fs::read(&src).unwrap();
        for m in &ms {
            bytes = mutate(&bytes, m);
        }
        let p = d.join("fuzz.mha");
        std::fs::write(&p, &bytes).unwrap();
        if let Ok(r) = SequenceReader::open(&p) {
            let (w, h) = (r.header().width, r.header().height);
            for f in r.flatten() {
                prop_assert_eq!(f.image.data.len(), w * h);
            }
        }
    }
}
