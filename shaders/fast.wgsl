// FAST-9/16 corner score and non-maximum suppression, OpenCV-exact (ORB.md §3).
// CPU twin: src/detect/fast.rs (detect_in); Rust twin of FastParams: src/gpu/fast.rs.
// Pixels are 8-bit, packed four to a u32 (little-endian), rows contiguous.

struct FastParams {
    width: u32,
    height: u32,
    threshold: u32,
    capacity: u32,
    // The scanned rectangle [x0, x1) × [y0, y1), already clipped to 3 px from the edges.
    x0: u32,
    y0: u32,
    x1: u32,
    y1: u32,
}

@group(0) @binding(0) var<uniform> fp: FastParams;
@group(0) @binding(1) var<storage, read> pixels: array<u32>;
@group(0) @binding(2) var<storage, read_write> scores: array<u32>;
// corners[0] is the count; then (x, y, score) triples.
@group(0) @binding(3) var<storage, read_write> corners: array<atomic<u32>>;

fn px(x: i32, y: i32) -> i32 {
    let i = u32(y) * fp.width + u32(x);
    return i32((pixels[i >> 2u] >> ((i & 3u) * 8u)) & 255u);
}

// Circle of radius 3 in OpenCV's order (src/detect/fast.rs CIRCLE).
const CX = array<i32, 16>(0, 1, 2, 3, 3, 3, 2, 1, 0, -1, -2, -3, -3, -3, -2, -1);
const CY = array<i32, 16>(3, 3, 2, 1, 0, -1, -2, -3, -3, -3, -2, -1, 0, 1, 2, 3);

// With A the smallest over the 16 arcs of 9 of the arc's brightest ring pixel and B the
// largest of the arc's darkest: a corner iff A < c − t or B > c + t, score max(c − A, B − c) − 1.
@compute @workgroup_size(16, 16)
fn fast_score(@builtin(global_invocation_id) id: vec3<u32>) {
    let x = id.x + fp.x0;
    let y = id.y + fp.y0;
    if (x >= fp.x1 || y >= fp.y1) { return; }
    let c = px(i32(x), i32(y));
    var ring: array<i32, 16>;
    for (var k = 0; k < 16; k++) {
        ring[k] = px(i32(x) + CX[k], i32(y) + CY[k]);
    }
    var a = 255;
    var b = 0;
    for (var s = 0; s < 16; s++) {
        var mx = 0;
        var mn = 255;
        for (var k = 0; k < 9; k++) {
            let v = ring[(s + k) & 15];
            mx = max(mx, v);
            mn = min(mn, v);
        }
        a = min(a, mx);
        b = max(b, mn);
    }
    let t = i32(fp.threshold);
    let hi = min(c + t, 255);
    let lo = max(c - t, 0);
    var score = 0u;
    if (a < lo || b > hi) {
        score = u32(clamp(max(c - a, b - c) - 1, 0, 255));
    }
    scores[y * fp.width + x] = score;
}

@compute @workgroup_size(16, 16)
fn fast_nms(@builtin(global_invocation_id) id: vec3<u32>) {
    let x = id.x + fp.x0;
    let y = id.y + fp.y0;
    if (x >= fp.x1 || y >= fp.y1) { return; }
    let w = fp.width;
    let i = y * w + x;
    let s = scores[i];
    if (s == 0u) { return; }
    let keep = s > scores[i - 1u] && s > scores[i + 1u] && s > scores[i - w - 1u] && s > scores[i - w] && s > scores[i - w + 1u]
        && s > scores[i + w - 1u] && s > scores[i + w] && s > scores[i + w + 1u];
    if (keep) {
        let n = atomicAdd(&corners[0], 1u);
        if (n < fp.capacity) {
            atomicStore(&corners[1u + 3u * n], x);
            atomicStore(&corners[2u + 3u * n], y);
            atomicStore(&corners[3u + 3u * n], s);
        }
    }
}
