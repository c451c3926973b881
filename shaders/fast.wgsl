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

// Pixel (x, y) of the image whose first word is `base` and rows are `width` wide.
fn px(base: u32, width: u32, x: i32, y: i32) -> i32 {
    let i = u32(y) * width + u32(x);
    return i32((pixels[base + (i >> 2u)] >> ((i & 3u) * 8u)) & 255u);
}

// Circle of radius 3 in OpenCV's order (src/detect/fast.rs CIRCLE).
const CX = array<i32, 16>(0, 1, 2, 3, 3, 3, 2, 1, 0, -1, -2, -3, -3, -3, -2, -1);
const CY = array<i32, 16>(3, 3, 2, 1, 0, -1, -2, -3, -3, -3, -2, -1, 0, 1, 2, 3);

// With A the smallest over the 16 arcs of 9 of the arc's brightest ring pixel and B the
// largest of the arc's darkest: a corner iff A < c − t or B > c + t, score max(c − A, B − c) − 1.
fn score_at(base: u32, width: u32, x: u32, y: u32, threshold: u32) -> u32 {
    let c = px(base, width, i32(x), i32(y));
    let t = i32(threshold);
    let hi = min(c + t, 255);
    let lo = max(c - t, 0);
    // Any 9 contiguous ring pixels hold two of the four compass ones (0, 4, 8, 12): with
    // fewer than two beyond the threshold on one side there is no corner (exact, cheap).
    var bright = 0;
    var dark = 0;
    for (var k = 0; k < 16; k += 4) {
        let v = px(base, width, i32(x) + CX[k], i32(y) + CY[k]);
        bright += i32(v > hi);
        dark += i32(v < lo);
    }
    if (bright < 2 && dark < 2) { return 0u; }
    var ring: array<i32, 16>;
    for (var k = 0; k < 16; k++) {
        ring[k] = px(base, width, i32(x) + CX[k], i32(y) + CY[k]);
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
    var score = 0u;
    if (a < lo || b > hi) {
        score = u32(clamp(max(c - a, b - c) - 1, 0, 255));
    }
    return score;
}

@compute @workgroup_size(16, 16)
fn fast_score(@builtin(global_invocation_id) id: vec3<u32>) {
    let x = id.x + fp.x0;
    let y = id.y + fp.y0;
    if (x >= fp.x1 || y >= fp.y1) { return; }
    scores[y * fp.width + x] = score_at(0u, fp.width, x, y, fp.threshold);
}

// A corner survives if its score beats all eight neighbours' (scores from `base`).
fn nms_keep(base: u32, i: u32, w: u32) -> bool {
    let s = scores[base + i];
    if (s == 0u) { return false; }
    let j = base + i;
    return s > scores[j - 1u] && s > scores[j + 1u] && s > scores[j - w - 1u] && s > scores[j - w] && s > scores[j - w + 1u]
        && s > scores[j + w - 1u] && s > scores[j + w] && s > scores[j + w + 1u];
}

@compute @workgroup_size(16, 16)
fn fast_nms(@builtin(global_invocation_id) id: vec3<u32>) {
    let x = id.x + fp.x0;
    let y = id.y + fp.y0;
    if (x >= fp.x1 || y >= fp.y1) { return; }
    let w = fp.width;
    let i = y * w + x;
    let s = scores[i];
    if (nms_keep(0u, i, w)) {
        let n = atomicAdd(&corners[0], 1u);
        if (n < fp.capacity) {
            atomicStore(&corners[1u + 3u * n], x);
            atomicStore(&corners[2u + 3u * n], y);
            atomicStore(&corners[3u + 3u * n], s);
        }
    }
}

// ---- Batched: one pyramid level of every frame (src/gpu/orb/).
@group(0) @binding(4) var<uniform> ol: OrbLevel;
@group(0) @binding(5) var<storage, read_write> counts: array<atomic<u32>>;
// Per corner: x | y << 16, FAST score.
@group(0) @binding(6) var<storage, read_write> corners_b: array<u32>;

// Scores over the whole level (zero outside the scan rectangle, so that stale scores of
// an earlier level never reach the suppression).
@compute @workgroup_size(16, 16)
fn fast_score_batch(@builtin(global_invocation_id) id: vec3<u32>) {
    let x = id.x;
    let y = id.y;
    let f = id.z;
    if (x >= ol.width || y >= ol.height || f >= ol.frames) { return; }
    var s = 0u;
    if (x >= ol.x0 && x < ol.x1 && y >= ol.y0 && y < ol.y1) {
        s = score_at(f * ol.frame_words + ol.offset, ol.width, x, y, ol.threshold);
    }
    scores[f * ol.score_stride + y * ol.width + x] = s;
}

// Suppression, then ORB's border (31 px): the level's corner list of each frame.
@compute @workgroup_size(16, 16)
fn fast_nms_batch(@builtin(global_invocation_id) id: vec3<u32>) {
    let x = id.x + ol.x0;
    let y = id.y + ol.y0;
    let f = id.z;
    if (x >= ol.x1 || y >= ol.y1 || f >= ol.frames) { return; }
    let border = 31u;
    if (x < border || y < border || x + border >= ol.width || y + border >= ol.height) { return; }
    let i = y * ol.width + x;
    if (nms_keep(f * ol.score_stride, i, ol.width)) {
        let n = atomicAdd(&counts[counter(STAGE_CORNERS, f, ol.level, ol.frames)], 1u);
        if (n < ol.capacity) {
            let e = 2u * (f * ol.list_per_frame + ol.list_base + n);
            corners_b[e] = x | (y << 16u);
            corners_b[e + 1u] = scores[f * ol.score_stride + i];
        }
    }
}
