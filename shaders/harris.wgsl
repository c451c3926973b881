// Harris response over the 7×7 block centred on each keypoint (ORB.md §6), integer
// gradient sums then OpenCV's f32 formula. CPU twin: src/detect/orb.rs (harris_response);
// Rust twin of HarrisParams: src/gpu/harris.rs. Pixels packed four to a u32.

struct HarrisParams {
    width: u32,
    height: u32,
    count: u32,
    pad: u32,
}

@group(0) @binding(0) var<uniform> hp: HarrisParams;
@group(0) @binding(1) var<storage, read> pixels: array<u32>;
// Keypoint positions, x | y << 16, at least 4 px from every edge.
@group(0) @binding(2) var<storage, read> points: array<u32>;
@group(0) @binding(3) var<storage, read_write> response: array<f32>;

fn px(base: u32, width: u32, x: i32, y: i32) -> i32 {
    let i = u32(y) * width + u32(x);
    return i32((pixels[base + (i >> 2u)] >> ((i & 3u) * 8u)) & 255u);
}

// The response at (cx, cy) of the image from word `base`, rows `width` wide.
fn harris_at(base: u32, width: u32, cx: i32, cy: i32) -> f32 {
    var a = 0;
    var b = 0;
    var c = 0;
    for (var y = cy - 3; y <= cy + 3; y++) {
        for (var x = cx - 3; x <= cx + 3; x++) {
            let ix = (px(base, width, x + 1, y) - px(base, width, x - 1, y)) * 2 + (px(base, width, x + 1, y - 1) - px(base, width, x - 1, y - 1)) + (px(base, width, x + 1, y + 1) - px(base, width, x - 1, y + 1));
            let iy = (px(base, width, x, y + 1) - px(base, width, x, y - 1)) * 2 + (px(base, width, x - 1, y + 1) - px(base, width, x - 1, y - 1)) + (px(base, width, x + 1, y + 1) - px(base, width, x + 1, y - 1));
            a += ix * ix;
            b += iy * iy;
            c += ix * iy;
        }
    }
    // scale = 1 / (4 · 7 · 255), scale⁴ = ((s·s)·s)·s, as src/detect/orb.rs.
    let s = 1.0 / 7140.0;
    let s4 = s * s * s * s;
    let fa = f32(a);
    let fb = f32(b);
    let fc = f32(c);
    let sum = fa + fb;
    return (fa * fb - fc * fc - 0.04 * sum * sum) * s4;
}

@compute @workgroup_size(64)
fn harris(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= hp.count) { return; }
    let p = points[k];
    response[k] = harris_at(0u, hp.width, i32(p & 0xffffu), i32(p >> 16u));
}

// ---- Batched: every corner that passed the score cut on one level of every frame
// (src/gpu/orb/); 256 invocations per frame stride over its list.
@group(0) @binding(4) var<uniform> ol: OrbLevel;
@group(0) @binding(5) var<storage, read> counts: array<u32>;
// Per entry: x | y << 16, then the response (f32 bits) written here.
@group(0) @binding(6) var<storage, read_write> scored: array<u32>;

@compute @workgroup_size(64)
fn harris_batch(@builtin(global_invocation_id) id: vec3<u32>) {
    let f = id.y;
    if (f >= ol.frames) { return; }
    let n = min(counts[counter(STAGE_SCORED, f, ol.level, ol.frames)], ol.capacity);
    let base = f * ol.frame_words + ol.offset;
    for (var k = id.x; k < n; k += 256u) {
        let e = 2u * (f * ol.list_per_frame + ol.list_base + k);
        let p = scored[e];
        scored[e + 1u] = bitcast<u32>(harris_at(base, ol.width, i32(p & 0xffffu), i32(p >> 16u)));
    }
}
