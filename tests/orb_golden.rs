//! ORB and FAST against OpenCV 5.1's own output on three images (tests/data/orb,
//! from ../shared/data/orb/golden): keypoint for keypoint and bit for bit, as sets.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::collections::HashMap;
use std::path::PathBuf;

use serde_json::Value;
use sonocal::detect::{fast, orb};
use sonocal::GrayImage;

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/orb")
        .join(name)
}

fn load(name: &str) -> (GrayImage, Value) {
    let img = sonocal::io::png::read_gray8(&data(&format!("{name}.png"))).expect("golden png");
    let json: Value = serde_json::from_str(
        &std::fs::read_to_string(data(&format!("{name}.opencv.json"))).expect("json"),
    )
    .expect("golden json");
    (img, json)
}

fn f32_of(v: &Value) -> f32 {
    v.as_f64().expect("number") as f32
}

fn check_orb(name: &str, nfeatures: usize) {
    let (img, json) = load(name);
    let golden = &json["orb"][nfeatures.to_string()];
    let gk = golden["keypoints"].as_array().expect("keypoints");
    let gd = golden["descriptors"].as_array().expect("descriptors");
    let ours = orb::detect_and_compute(&img, nfeatures);
    // Key: octave and the exact position bits.
    let mut by_key: HashMap<(u32, u32, u32), usize> = HashMap::new();
    for (i, k) in ours.keypoints.iter().enumerate() {
        by_key.insert((k.octave, k.x.to_bits(), k.y.to_bits()), i);
    }
    let mut missing = Vec::new();
    let mut mismatched = Vec::new();
    for (g, d) in gk.iter().zip(gd) {
        let key = (
            g["octave"].as_u64().expect("octave") as u32,
            f32_of(&g["x"]).to_bits(),
            f32_of(&g["y"]).to_bits(),
        );
        let Some(&i) = by_key.get(&key) else {
            missing.push(g.clone());
            continue;
        };
        let k = ours.keypoints[i];
        let hex: String = ours.descriptors[i]
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        let same = k.size.to_bits() == f32_of(&g["size"]).to_bits()
            && k.angle.to_bits() == f32_of(&g["angle"]).to_bits()
            && k.response.to_bits() == f32_of(&g["response"]).to_bits()
            && hex == d.as_str().expect("hex");
        if !same {
            mismatched.push(format!("{g} desc {d}\n   ours {k:?} desc {hex}"));
        }
    }
    assert!(
        missing.is_empty() && mismatched.is_empty() && ours.keypoints.len() == gk.len(),
        "{name} nfeatures={nfeatures}: ours {} vs OpenCV {}; {} missing (first {:?}); {} mismatched (first {:?})",
        ours.keypoints.len(),
        gk.len(),
        missing.len(),
        missing.first(),
        mismatched.len(),
        mismatched.first()
    );
}

fn check_fast(name: &str) {
    let (img, json) = load(name);
    let golden: Vec<(u32, u32, u8)> = json["fast_t20_nms"]
        .as_array()
        .expect("fast")
        .iter()
        .map(|c| {
            (
                f32_of(&c["x"]) as u32,
                f32_of(&c["y"]) as u32,
                f32_of(&c["response"]) as u8,
            )
        })
        .collect();
    let mut ours: Vec<(u32, u32, u8)> = fast::detect(&img, 20, true)
        .iter()
        .map(|c| (c.x, c.y, c.score))
        .collect();
    let mut g = golden.clone();
    ours.sort();
    g.sort();
    let first_diff = ours.iter().zip(&g).position(|(a, b)| a != b);
    assert!(
        ours == g,
        "{name}: {} corners vs OpenCV {}; first difference at sorted index {first_diff:?}",
        ours.len(),
        g.len()
    );
}

#[test]
fn fast_set_equals_opencv_speckle_a() {
    check_fast("speckle_a");
}
#[test]
fn fast_set_equals_opencv_speckle_b() {
    check_fast("speckle_b");
}
#[test]
fn fast_set_equals_opencv_plus_frame() {
    check_fast("plus_fcal12_frame100");
}
#[test]
fn orb500_bit_exact_speckle_a() {
    check_orb("speckle_a", 500);
}
#[test]
fn orb500_bit_exact_speckle_b() {
    check_orb("speckle_b", 500);
}
#[test]
fn orb500_bit_exact_plus_frame() {
    check_orb("plus_fcal12_frame100", 500);
}
#[test]
fn orb10_bit_exact_speckle_a() {
    check_orb("speckle_a", 10);
}
#[test]
fn orb10_bit_exact_speckle_b() {
    check_orb("speckle_b", 10);
}
#[test]
fn orb10_bit_exact_plus_frame() {
    check_orb("plus_fcal12_frame100", 10);
}

#[test]
fn fast_matches_slow_reference_on_golden_image() {
    let (img, _) = load("speckle_a");
    let mut a: Vec<_> = fast::detect(&img, 20, true);
    let mut b: Vec<_> = fast::detect_reference(&img, 20);
    a.sort_by_key(|c| (c.y, c.x));
    b.sort_by_key(|c| (c.y, c.x));
    assert_eq!(a, b);
}
