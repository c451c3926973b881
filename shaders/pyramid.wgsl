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
