// OpenCV's KeyPointsFilter::retainBest on the GPU (ORB.md §5): keep every point whose
// response is at least the n-th largest, ties at the boundary included. CPU twin:
// src/detect/orb.rs (retain_best); host: src/gpu/orb/. One workgroup per frame,
// one dispatch per level; the kept points are compacted in no fixed order (the host
// restores the scan order).

@group(0) @binding(0) var<uniform> ol: OrbLevel;
@group(0) @binding(1) var<storage, read_write> counts: array<atomic<u32>>;
// Corners: x | y << 16, FAST score (2 words). Scored: x | y << 16, Harris response bits
// (2 words). Kept: x | y << 16, response bits, angle bits (3 words).
@group(0) @binding(2) var<storage, read> corners: array<u32>;
@group(0) @binding(3) var<storage, read_write> scored: array<u32>;
@group(0) @binding(4) var<storage, read_write> kept: array<u32>;

const WG: u32 = 256u;
var<workgroup> hist: array<atomic<u32>, 256>;
var<workgroup> boundary: u32;

// Keep 2·quota corners by FAST score: the boundary score from a 256-bin histogram.
@compute @workgroup_size(256)
fn retain_fast(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let f = wid.x;
    let n = min(atomicLoad(&counts[counter(STAGE_CORNERS, f, ol.level, ol.frames)]), ol.capacity);
    let want = 2u * ol.quota;
    atomicStore(&hist[lid], 0u);
    workgroupBarrier();
    let first = f * ol.list_per_frame + ol.list_base;
    for (var k = lid; k < n; k += WG) {
        atomicAdd(&hist[min(corners[2u * (first + k) + 1u], 255u)], 1u);
    }
    workgroupBarrier();
    if (lid == 0u) {
        var b = 0u;
        if (n > want) {
            var cum = 0u;
            for (var s = 255i; s >= 0; s--) {
                cum += atomicLoad(&hist[u32(s)]);
                if (cum >= want) { b = u32(s); break; }
            }
            // want == 0 keeps nothing.
            if (want == 0u) { b = 256u; }
        }
        boundary = b;
    }
    let cut = workgroupUniformLoad(&boundary);
    for (var k = lid; k < n; k += WG) {
        let e = 2u * (first + k);
        if (corners[e + 1u] >= cut) {
            let slot = atomicAdd(&counts[counter(STAGE_SCORED, f, ol.level, ol.frames)], 1u);
            let o = 2u * (first + slot);
            scored[o] = corners[e];
            scored[o + 1u] = 0u;
        }
    }
}

// Keep `quota` scored corners by Harris response: a point stays when fewer than `quota`
// responses are strictly larger than its own.
@compute @workgroup_size(256)
fn retain_harris(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let f = wid.x;
    let n = min(atomicLoad(&counts[counter(STAGE_SCORED, f, ol.level, ol.frames)]), ol.capacity);
    let first = f * ol.list_per_frame + ol.list_base;
    let out = f * ol.kept_per_frame + ol.kept_base;
    for (var k = lid; k < n; k += WG) {
        let r = bitcast<f32>(scored[2u * (first + k) + 1u]);
        var stays = n <= ol.quota;
        if (!stays && ol.quota > 0u) {
            var larger = 0u;
            for (var j = 0u; j < n && larger < ol.quota; j++) {
                if (bitcast<f32>(scored[2u * (first + j) + 1u]) > r) { larger++; }
            }
            stays = larger < ol.quota;
        }
        if (stays) {
            let slot = atomicAdd(&counts[counter(STAGE_KEPT, f, ol.level, ol.frames)], 1u);
            if (slot < ol.kept_capacity) {
                let o = 3u * (out + slot);
                kept[o] = scored[2u * (first + k)];
                kept[o + 1u] = scored[2u * (first + k) + 1u];
                kept[o + 2u] = 0u;
            }
        }
    }
}
