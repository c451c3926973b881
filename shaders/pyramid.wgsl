// One pyramid level from the previous one: OpenCV's bit-exact INTER_LINEAR_EXACT resize
// (ORB.md §1). CPU twin: src/detect/pyramid.rs (resize_linear_exact); Rust twin of
// ResizeParams: src/gpu/pyramid.rs. The f64 source positions become per-column and
// per-row (tap, w0, w1) tables on the CPU, so the shader is integer arithmetic only.
// Pixels are 8-bit, packed four to a u32 (little-endian).

struct ResizeParams {
    src_width: u32,
    src_height: u32,
    dst_width: u32,
    dst_height: u32,
}

@group(0) @binding(0) var<uniform> rp: ResizeParams;
@group(0) @binding(1) var<storage, read> src: array<u32>;
// Per destination column: (x0, w0, w1); per destination row: (y0, w0, w1).
@group(0) @binding(2) var<storage, read> xtab: array<u32>;
@group(0) @binding(3) var<storage, read> ytab: array<u32>;
// One u32 per destination pixel (value 0..255).
@group(0) @binding(4) var<storage, read_write> dst: array<u32>;

fn px(x: u32, y: u32) -> u32 {
    let i = y * rp.src_width + x;
    return (src[i >> 2u] >> ((i & 3u) * 8u)) & 255u;
}

// 8.8 fixed point horizontal value of source row y at destination column dx.
fn hval(dx: u32, y: u32) -> u32 {
    let x0 = xtab[3u * dx];
    let x1 = min(x0 + 1u, rp.src_width - 1u);
    return px(x0, y) * xtab[3u * dx + 1u] + px(x1, y) * xtab[3u * dx + 2u];
}

@compute @workgroup_size(16, 16)
fn resize(@builtin(global_invocation_id) id: vec3<u32>) {
    let dx = id.x;
    let dy = id.y;
    if (dx >= rp.dst_width || dy >= rp.dst_height) { return; }
    let y0 = ytab[3u * dy];
    let y1 = min(y0 + 1u, rp.src_height - 1u);
    let v = hval(dx, y0) * ytab[3u * dy + 1u] + hval(dx, y1) * ytab[3u * dy + 2u];
    dst[dy * rp.dst_width + dx] = min((v + 32768u) >> 16u, 255u);
}

// ---- Batched: level `ol.level` of every frame from the level before it, in place in the
// frames' level buffer (src/gpu/orb/); one invocation per destination word.
@group(0) @binding(5) var<uniform> ol: OrbLevel;
@group(0) @binding(6) var<storage, read_write> levels: array<u32>;

fn level_px(base: u32, x: u32, y: u32) -> u32 {
    let i = y * ol.src_width + x;
    return (levels[base + (i >> 2u)] >> ((i & 3u) * 8u)) & 255u;
}

fn level_hval(base: u32, dx: u32, y: u32) -> u32 {
    let t = 3u * (ol.xtab_base + dx);
    let x0 = xtab[t];
    let x1 = min(x0 + 1u, ol.src_width - 1u);
    return level_px(base, x0, y) * xtab[t + 1u] + level_px(base, x1, y) * xtab[t + 2u];
}

@compute @workgroup_size(64)
fn resize_batch(@builtin(global_invocation_id) id: vec3<u32>) {
    let word = id.x;
    let f = id.y;
    let n = ol.width * ol.height;
    if (4u * word >= n || f >= ol.frames) { return; }
    let src = f * ol.frame_words + ol.src_offset;
    var packed = 0u;
    for (var j = 0u; j < 4u; j++) {
        let i = 4u * word + j;
        if (i >= n) { break; }
        let dx = i % ol.width;
        let dy = i / ol.width;
        let t = 3u * (ol.ytab_base + dy);
        let y0 = ytab[t];
        let y1 = min(y0 + 1u, ol.src_height - 1u);
        let v = level_hval(src, dx, y0) * ytab[t + 1u] + level_hval(src, dx, y1) * ytab[t + 2u];
        packed |= min((v + 32768u) >> 16u, 255u) << (8u * j);
    }
    levels[f * ol.frame_words + ol.offset + word] = packed;
}
