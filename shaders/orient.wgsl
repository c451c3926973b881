// Intensity-centroid orientation on the radius-15 patch (ORB.md §7): integer moments,
// then OpenCV's fastAtan2 in f32. CPU twin: src/detect/orb.rs (ic_angle, fast_atan2);
// Rust twin of OrientParams: src/gpu/orient.rs. Pixels packed four to a u32.

struct OrientParams {
    width: u32,
    height: u32,
    count: u32,
    pad: u32,
}

@group(0) @binding(0) var<uniform> op: OrientParams;
@group(0) @binding(1) var<storage, read> pixels: array<u32>;
// Keypoint positions, x | y << 16, at least 15 px from every edge.
@group(0) @binding(2) var<storage, read> points: array<u32>;
@group(0) @binding(3) var<storage, read_write> angle: array<f32>;

// Row half-widths of the circular patch (src/detect/orb.rs UMAX).
const UMAX = array<i32, 16>(15, 15, 15, 15, 14, 14, 14, 13, 13, 12, 11, 10, 9, 8, 6, 3);

fn px(base: u32, width: u32, x: i32, y: i32) -> i32 {
    let i = u32(y) * width + u32(x);
    return i32((pixels[base + (i >> 2u)] >> ((i & 3u) * 8u)) & 255u);
}

// OpenCV's fastAtan2 (degrees, [0, 360)); coefficients as (float)c · (float)(180/π).
fn fast_atan2(y: f32, x: f32) -> f32 {
    let k = 57.29577951308232;
    let p1 = f32(0.9997878412794807) * f32(k);
    let p3 = f32(-0.3258083974640975) * f32(k);
    let p5 = f32(0.1555786518463281) * f32(k);
    let p7 = f32(-0.04432655554792128) * f32(k);
    let ax = abs(x);
    let ay = abs(y);
    let eps = f32(2.220446049250313e-16);
    var a: f32;
    if (ax >= ay) {
        let c = ay / (ax + eps);
        let c2 = c * c;
        a = (((p7 * c2 + p5) * c2 + p3) * c2 + p1) * c;
    } else {
        let c = ax / (ay + eps);
        let c2 = c * c;
        a = 90.0 - (((p7 * c2 + p5) * c2 + p3) * c2 + p1) * c;
    }
    if (x < 0.0) { a = 180.0 - a; }
    if (y < 0.0) { a = 360.0 - a; }
    return a;
}

// The intensity-centroid angle at (cx, cy) of the image from word `base`.
fn angle_at(base: u32, width: u32, cx: i32, cy: i32) -> f32 {
    var m01 = 0;
    var m10 = 0;
    for (var u = -15; u <= 15; u++) {
        m10 += u * px(base, width, cx + u, cy);
    }
    for (var v = 1; v <= 15; v++) {
        let d = UMAX[v];
        var v_sum = 0;
        for (var u = -d; u <= d; u++) {
            let plus = px(base, width, cx + u, cy + v);
            let minus = px(base, width, cx + u, cy - v);
            v_sum += plus - minus;
            m10 += u * (plus + minus);
        }
        m01 += v * v_sum;
    }
    return fast_atan2(f32(m01), f32(m10));
}

@compute @workgroup_size(64)
fn orient(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= op.count) { return; }
    let p = points[k];
    angle[k] = angle_at(0u, op.width, i32(p & 0xffffu), i32(p >> 16u));
}

// ---- Batched: every kept keypoint of one level of every frame (src/gpu/orb/).
@group(0) @binding(4) var<uniform> ol: OrbLevel;
@group(0) @binding(5) var<storage, read> counts: array<u32>;
// Per kept keypoint: x | y << 16, response bits, then the angle (f32 bits) written here.
@group(0) @binding(6) var<storage, read_write> kept: array<u32>;

@compute @workgroup_size(64)
fn orient_batch(@builtin(global_invocation_id) id: vec3<u32>) {
    let f = id.y;
    if (f >= ol.frames) { return; }
    let n = min(counts[counter(STAGE_KEPT, f, ol.level, ol.frames)], ol.kept_capacity);
    let base = f * ol.frame_words + ol.offset;
    for (var k = id.x; k < n; k += 256u) {
        let e = 3u * (f * ol.kept_per_frame + ol.kept_base + k);
        let p = kept[e];
        kept[e + 2u] = bitcast<u32>(angle_at(base, ol.width, i32(p & 0xffffu), i32(p >> 16u)));
    }
}
