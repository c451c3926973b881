//! Golden bytes from pyigtl (an independent implementation, PyPI): messages it encodes are
//! decoded here to what it says they hold, and re-encoded byte for byte, in header
//! versions 1 and 2. The Python with pyigtl is `SONOCAL_PYTHON` (`.ci/run` makes a venv);
//! without it the test says it skipped, and with `SONOCAL_REQUIRE_PEERS=1` (CI) it fails.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::path::Path;

use sonocal_igtl::{
    encode_message, split_body, Envelope, Header, Image, Meta, StringMsg, Transform, HEADER_SIZE,
};

#[test]
fn pyigtl_messages_decode_and_reencode_byte_identical() {
    let Some(py) = common::python("pyigtl golden test") else {
        return;
    };
    let scratch = common::scratch("igtl-golden");
    let dir = scratch.as_ref() as &Path;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/pyigtl_golden.py");
    let o = std::process::Command::new(&py)
        .arg(&script)
        .arg(dir)
        .output()
        .expect("run python");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let golden: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("golden.json")).unwrap()).unwrap();
    let cases = golden.as_array().unwrap();
    assert_eq!(cases.len(), 6);
    for case in cases {
        let file = case["file"].as_str().unwrap();
        let bytes = std::fs::read(dir.join(file)).unwrap();
        let mut hb = [0u8; HEADER_SIZE];
        hb.copy_from_slice(&bytes[..HEADER_SIZE]);
        let h = Header::decode(&hb);
        let body_bytes = &bytes[HEADER_SIZE..];
        assert_eq!(h.body_size as usize, body_bytes.len(), "{file}");
        assert_eq!(h.crc, sonocal_igtl::crc64(body_bytes, 0), "{file}: CRC");
        assert_eq!(
            h.version as u64,
            case["header_version"].as_u64().unwrap(),
            "{file}"
        );
        assert_eq!(
            h.type_name.as_str(),
            case["type"].as_str().unwrap(),
            "{file}"
        );
        assert_eq!(
            h.device_name.as_str(),
            case["device_name"].as_str().unwrap(),
            "{file}"
        );
        let t = case["timestamp"].as_f64().unwrap();
        assert!(
            (h.timestamp_s() - t).abs() < 1e-6,
            "{file}: {} vs {t}",
            h.timestamp_s()
        );
        let body = split_body(&h, body_bytes).expect(file);
        let want_meta = case["metadata"].as_object().unwrap();
        assert_eq!(body.metadata.len(), want_meta.len(), "{file}");
        for m in &body.metadata {
            let k = std::str::from_utf8(m.key).unwrap();
            assert_eq!(
                std::str::from_utf8(m.value).unwrap(),
                want_meta[k].as_str().unwrap(),
                "{file}: {k}"
            );
        }
        // Re-encode from what was decoded.
        let mut out = Vec::new();
        let metadata: Vec<Meta<'_>> = body.metadata.clone();
        let env = Envelope {
            version: h.version,
            type_name: h.type_name,
            device_name: h.device_name,
            timestamp: h.timestamp,
            msg_id: body.ext.map_or(0, |e| e.msg_id),
            metadata: body
                .ext
                .filter(|e| e.meta_header_size > 0)
                .map(|_| metadata.as_slice()),
        };
        match case["type"].as_str().unwrap() {
            "IMAGE" => {
                let img = Image::decode(body.content).expect(file);
                let size: Vec<u64> = case["size"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_u64().unwrap())
                    .collect();
                assert_eq!(img.size.map(u64::from).to_vec(), size, "{file}");
                for (s, w) in img
                    .spacing()
                    .iter()
                    .zip(case["spacing"].as_array().unwrap())
                {
                    assert!(
                        (*s as f64 - w.as_f64().unwrap()).abs() < 1e-6,
                        "{file}: spacing"
                    );
                }
                let sum: u64 = img.pixels.iter().map(|&v| v as u64).sum();
                assert_eq!(sum, case["pixels_sum"].as_u64().unwrap(), "{file}");
                encode_message(&mut out, &env, |o| img.encode(o)).unwrap();
            }
            "TRANSFORM" => {
                let t = Transform::decode(body.content).expect(file);
                let rows = t.to_rows();
                for (r, w) in rows.iter().zip(case["matrix"].as_array().unwrap()) {
                    for (a, b) in r.iter().zip(w.as_array().unwrap()) {
                        let b = b.as_f64().unwrap();
                        assert!((a - b).abs() <= 1e-4 * b.abs().max(1.0), "{file}: {rows:?}");
                    }
                }
                encode_message(&mut out, &env, |o| t.encode(o)).unwrap();
            }
            "STRING" => {
                let s = StringMsg::decode(body.content).expect(file);
                assert_eq!(
                    std::str::from_utf8(s.text).unwrap(),
                    case["text"].as_str().unwrap()
                );
                let mut r = Ok(());
                encode_message(&mut out, &env, |o| r = s.encode(o)).unwrap();
                r.unwrap();
            }
            t => panic!("{t}"),
        }
        assert_eq!(out, bytes, "{file}: re-encoded bytes differ");
    }
}
