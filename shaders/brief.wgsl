// Rotated BRIEF on the 7×7 float-Gaussian-blurred level (ORB.md §9), each sample blurred
// on demand. CPU twin: src/detect/orb.rs (describe, blurred_at); Rust twins: src/gpu/brief.rs.
// Pixels packed four to a u32.

struct BriefParams {
    width: u32,
    height: u32,
    count: u32,
    pad: u32,
    // The σ = 2 taps, k0..k6 (src/detect/orb.rs blur_taps), in two vec4s.
    taps_lo: vec4<f32>,
    taps_hi: vec4<f32>,
}

// A keypoint in level coordinates with cos/sin of its angle (computed on the CPU as OpenCV).
struct BriefPoint {
    x: u32,
    y: u32,
    cos_a: f32,
    sin_a: f32,
}

@group(0) @binding(0) var<uniform> bp: BriefParams;
@group(0) @binding(1) var<storage, read> pixels: array<u32>;
@group(0) @binding(2) var<storage, read> points: array<BriefPoint>;
// OpenCV's bit_pattern_31_: 256 pairs (x1, y1, x2, y2).
@group(0) @binding(3) var<storage, read> pattern: array<vec4<i32>, 256>;
// 8 words (32 bytes, little-endian) per keypoint.
@group(0) @binding(4) var<storage, read_write> desc: array<u32>;

// Where one image's pixels are: its first word and its row width.
struct Image {
    base: u32,
    width: u32,
}

fn px(im: Image, x: i32, y: i32) -> f32 {
    let i = u32(y) * im.width + u32(x);
    return f32((pixels[im.base + (i >> 2u)] >> ((i & 3u) * 8u)) & 255u);
}

fn tap(i: i32) -> f32 {
    if (i < 4) { return bp.taps_lo[i]; }
    return bp.taps_hi[i - 4];
}

// Row filter Σ k_i·I in tap order, then the symmetric column filter, rounded half to even.
fn blurred(im: Image, x: i32, y: i32) -> i32 {
    var rows: array<f32, 7>;
    for (var j = 0; j < 7; j++) {
        var s = 0.0;
        for (var i = 0; i < 7; i++) {
            s += tap(i) * px(im, x + i - 3, y + j - 3);
        }
        rows[j] = s;
    }
    var s = tap(3) * rows[3];
    for (var k = 1; k <= 3; k++) {
        s += tap(3 + k) * (rows[3 + k] + rows[3 - k]);
    }
    return i32(clamp(round(s), 0.0, 255.0));
}

fn sample(im: Image, p: BriefPoint, qx: i32, qy: i32) -> i32 {
    let fx = f32(qx);
    let fy = f32(qy);
    let ix = i32(round(fx * p.cos_a - fy * p.sin_a));
    let iy = i32(round(fx * p.sin_a + fy * p.cos_a));
    return blurred(im, i32(p.x) + ix, i32(p.y) + iy);
}

// The 32-byte descriptor of `p` as 8 little-endian words into desc[8·slot…].
fn describe(im: Image, p: BriefPoint, slot: u32) {
    for (var w = 0u; w < 8u; w++) {
        var word = 0u;
        for (var byte = 0u; byte < 4u; byte++) {
            var val = 0u;
            for (var j = 0u; j < 8u; j++) {
                let q = pattern[(4u * w + byte) * 8u + j];
                if (sample(im, p, q.x, q.y) < sample(im, p, q.z, q.w)) {
                    val |= 1u << j;
                }
            }
            word |= val << (8u * byte);
        }
        desc[8u * slot + w] = word;
    }
}

@compute @workgroup_size(64)
fn brief(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= bp.count) { return; }
    describe(Image(0u, bp.width), points[k], k);
}

// ---- Batched: keypoints of any frame and level of the frames' level buffer
// (src/gpu/orb/); each names its image.
@group(0) @binding(5) var<storage, read> images: array<Image>;

@compute @workgroup_size(64)
fn brief_batch(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= bp.count) { return; }
    describe(images[k], points[k], k);
}
