// Steel-ball marker detection for a batch of frames (docs/model.md), four passes:
// markers_columns (column sums), markers_rows (their running sums along each row),
// markers_response (the streak response, six reads a pixel), markers_select (one
// workgroup per frame: threshold, candidates, greedy suppression, sub-pixel centres).
// CPU twin: src/detect/markers/ (streak_response, threshold_from_histogram,
// streak_peaks, refine); Rust twin of MarkerParams: src/gpu/markers.rs.
// Pixels are 8-bit, packed four to a u32 (little-endian); frame f starts at word
// f · words_per_frame. Integer arithmetic up to the peaks; the refinement is f32.

struct MarkerParams {
    width: u32,
    height: u32,
    // Frames in this dispatch, and the index of the first in the whole batch.
    frames: u32,
    base: u32,
    words_per_frame: u32,
    // Candidate slots per frame (more candidates: the frame is flagged for the CPU).
    capacity: u32,
    half: u32,
    gap: u32,
    flank: u32,
    tall: u32,
    // Rows from the box above's top down to the centre box's top.
    lift: u32,
    sep_x: u32,
    sep_y: u32,
    centre_n: i32,
    flank_n: i32,
    denominator: i32,
    min_contrast: u32,
    peak_limit: u32,
    max_markers: u32,
    // The refinement's window: rows above and below the box top, the most rows between
    // runs of one echo, and the columns either side of the candidate it looks at.
    up_rows: u32,
    down_rows: u32,
    gap_rows: u32,
    reach: u32,
    radius_u: f32,
    radius_v: f32,
    // The comet tail's period, rows.
    period: f32,
    pad0: u32,
}

@group(0) @binding(0) var<uniform> mp: MarkerParams;
@group(0) @binding(1) var<storage, read> pixels: array<u32>;
// Per frame of the dispatch, width × height words: column sums (then, in place, their
// running sums along each row), and responses.
@group(0) @binding(2) var<storage, read_write> columns: array<u32>;
@group(0) @binding(3) var<storage, read_write> response: array<i32>;
@group(0) @binding(4) var<storage, read_write> candidates: array<u32>;
// Per frame of the whole batch, OUT_WORDS words: status, detections, candidates,
// threshold (grey levels); then MAX_OUT × (u, v, response, pixel index).
@group(0) @binding(5) var<storage, read_write> results: array<u32>;

const MAX_OUT: u32 = 64u;
// Rows of a refinement window (the host refuses larger radii).
const MAX_PROFILE: u32 = 256u;
const FLAT_LEVELS: i32 = 3;
const EDGE_LEVELS: i32 = 6;
const CENTRING_ROUNDS: i32 = 4;
const OUT_WORDS: u32 = 260u; // 4 + 4 · MAX_OUT
const MAX_PEAKS: u32 = 256u;
const BINS: u32 = 512u;
const SAMPLE_STRIDE: u32 = 7u;
const MAD_SCALE_E4: i32 = 44478;
// 0: not written (the host clears the buffer first).
const STATUS_OK: u32 = 1u;
const STATUS_OVERFLOW: u32 = 2u;
const NONE: u32 = 0xffffffffu;
const WG: u32 = 256u;

fn frame_px(f: u32, x: i32, y: i32) -> u32 {
    let i = u32(y) * mp.width + u32(x);
    return (pixels[f * mp.words_per_frame + (i >> 2u)] >> ((i & 3u) * 8u)) & 255u;
}

// Column sums over `tall` rows from each row y ≤ height − tall: one invocation per column.
@compute @workgroup_size(64)
fn markers_columns(@builtin(global_invocation_id) id: vec3<u32>) {
    let x = id.x;
    let f = id.y;
    if (x >= mp.width || f >= mp.frames) { return; }
    let base = f * mp.width * mp.height;
    var s = 0u;
    for (var y = 0u; y < mp.tall; y++) {
        s += frame_px(f, i32(x), i32(y));
    }
    columns[base + x] = s;
    for (var y = 1u; y <= mp.height - mp.tall; y++) {
        s = s + frame_px(f, i32(x), i32(y + mp.tall - 1u)) - frame_px(f, i32(x), i32(y - 1u));
        columns[base + y * mp.width + x] = s;
    }
}

// Running sums along each row of column sums, in place: one invocation per row.
@compute @workgroup_size(64)
fn markers_rows(@builtin(global_invocation_id) id: vec3<u32>) {
    let y = id.x;
    let f = id.y;
    if (y > mp.height - mp.tall || f >= mp.frames) { return; }
    let row = f * mp.width * mp.height + y * mp.width;
    var s = 0u;
    for (var x = 0u; x < mp.width; x++) {
        s += columns[row + x];
        columns[row + x] = s;
    }
}

// Sum of the column sums over [x0, x1] from the row's running sums.
fn box_sum(row: u32, x0: u32, x1: u32) -> i32 {
    var below = 0u;
    if (x0 > 0u) { below = columns[row + x0 - 1u]; }
    return i32(columns[row + x1] - below);
}

// centre_sum · flank_n − max(max(left, right) · centre_n, above · flank_n), zero where the
// boxes leave the frame.
@compute @workgroup_size(16, 16)
fn markers_response(@builtin(global_invocation_id) id: vec3<u32>) {
    let x = id.x;
    let y = id.y;
    let f = id.z;
    if (x >= mp.width || y >= mp.height || f >= mp.frames) { return; }
    let reach = mp.gap + mp.flank;
    let plane = f * mp.width * mp.height;
    var r = 0i;
    if (y >= mp.lift && y < mp.height - mp.tall && x >= reach && x < mp.width - reach) {
        let row = plane + y * mp.width;
        let over = plane + (y - mp.lift) * mp.width;
        let c = box_sum(row, x - mp.half, x + mp.half);
        let left = box_sum(row, x - reach, x - mp.gap - 1u);
        let right = box_sum(row, x + mp.gap + 1u, x + reach);
        let above = box_sum(over, x - mp.half, x + mp.half);
        r = c * mp.flank_n - max(max(left, right) * mp.centre_n, above * mp.flank_n);
    }
    response[plane + y * mp.width + x] = r;
}

var<workgroup> hist: array<atomic<u32>, BINS>;
var<workgroup> found: atomic<u32>;
var<workgroup> found_total: u32;
var<workgroup> threshold_gl: i32;
var<workgroup> best_r: array<i32, WG>;
var<workgroup> best_i: array<u32, WG>;
var<workgroup> winner: u32;
var<workgroup> peak_i: array<u32, MAX_PEAKS>;
var<workgroup> peak_count: u32;
var<workgroup> fine: array<vec3<f32>, MAX_PEAKS>;

fn bin_of(r: i32) -> u32 {
    // Floor division by a positive denominator, clamped into [-256, 256).
    var q = r / mp.denominator;
    if (q * mp.denominator > r) { q -= 1; }
    return u32(clamp(q + 256, 0, i32(BINS) - 1));
}

// Rank n/2 of the sampled histogram (median) and of |bin − median| (MAD); the threshold
// median + max(⌈11.8608 · MAD⌉, min_contrast), at most 256 grey levels.
fn threshold_of_histogram() -> i32 {
    var n = 0u;
    for (var b = 0u; b < BINS; b++) { n += atomicLoad(&hist[b]); }
    let rank = n / 2u;
    var cum = 0u;
    var med = 0u;
    for (var b = 0u; b < BINS; b++) {
        cum += atomicLoad(&hist[b]);
        if (cum > rank) { med = b; break; }
    }
    cum = 0u;
    var mad = 0u;
    for (var d = 0u; d < BINS; d++) {
        var c = 0u;
        if (med + d < BINS) { c += atomicLoad(&hist[med + d]); }
        if (d > 0u && d <= med) { c += atomicLoad(&hist[med - d]); }
        cum += c;
        if (cum > rank) { mad = d; break; }
    }
    let spread = (i32(mad) * MAD_SCALE_E4 + 9999) / 10000;
    return min(i32(med) - 256 + max(spread, i32(mp.min_contrast)), 256);
}

// Is (r, i) ahead of (rb, ib): stronger, or as strong and earlier in row-major order.
fn ahead(r: i32, i: u32, rb: i32, ib: u32) -> bool {
    if (i == NONE) { return false; }
    if (ib == NONE) { return true; }
    return r > rb || (r == rb && i < ib);
}

fn pxi(f: u32, x: i32, y: i32) -> i32 {
    let xc = clamp(x, 0, i32(mp.width) - 1);
    let yc = clamp(y, 0, i32(mp.height) - 1);
    return i32(frame_px(f, xc, yc));
}

// Three-column sums about column xi of rows top .. top + n − 1.
fn column_sums(f: u32, xi: i32, top: i32, n: u32, prof: ptr<function, array<i32, MAX_PROFILE>>) {
    for (var i = 0u; i < n; i++) {
        let y = top + i32(i);
        (*prof)[i] = pxi(f, xi - 1, y) + pxi(f, xi, y) + pxi(f, xi + 1, y);
    }
}

// The k-th smallest of prof[0 .. n) (0-based), by counting.
fn kth_smallest(prof: ptr<function, array<i32, MAX_PROFILE>>, n: u32, k: u32) -> i32 {
    for (var i = 0u; i < n; i++) {
        let x = (*prof)[i];
        var below = 0u;
        var equal = 0u;
        for (var j = 0u; j < n; j++) {
            let y = (*prof)[j];
            if (y < x) { below++; } else if (y == x) { equal++; }
        }
        if (below <= k && k < below + equal) { return x; }
    }
    return (*prof)[0];
}

fn half_up(prof: ptr<function, array<i32, MAX_PROFILE>>, r: u32, bg: i32, pk: i32) -> bool {
    return 2 * (*prof)[r] >= bg + pk;
}

// src/detect/markers/centre.rs `cap_run`: (first row, last row, 1, background + peak) or 0s.
fn cap_run(prof: ptr<function, array<i32, MAX_PROFILE>>, n: u32, box0: u32, box1_in: u32, gap: u32) -> vec4<i32> {
    let box1 = min(box1_in, n - 1u);
    var pk = box0;
    for (var r = box0; r <= box1; r++) {
        if ((*prof)[r] > (*prof)[pk]) { pk = r; }
    }
    let s_pk = (*prof)[pk];
    var bg = 0;
    if (pk >= 3u) {
        bg = kth_smallest(prof, pk, pk / 4u);
    } else {
        bg = (*prof)[0];
        for (var r = 1u; r < n; r++) { bg = min(bg, (*prof)[r]); }
    }
    if (s_pk <= bg) { return vec4<i32>(0); }
    var a = pk;
    while (a > 0u && half_up(prof, a - 1u, bg, s_pk)) { a--; }
    loop {
        var lo = 0u;
        if (a > gap) { lo = a - gap; }
        var found = false;
        var r = 0u;
        for (var q = a; q > lo; q--) {
            if (half_up(prof, q - 1u, bg, s_pk)) { found = true; r = q - 1u; break; }
        }
        if (!found) { break; }
        var top = r;
        while (top > 0u && half_up(prof, top - 1u, bg, s_pk)) { top--; }
        var strong = false;
        for (var q = top; q <= r; q++) {
            if (4 * (*prof)[q] >= bg + 3 * s_pk) { strong = true; }
        }
        if (!strong) { break; }
        a = top;
    }
    var b = a;
    while (b + 1u < n && half_up(prof, b + 1u, bg, s_pk)) { b++; }
    return vec4<i32>(i32(a), i32(b), 1, bg + s_pk);
}

// src/detect/markers/centre.rs `echo_row`; `level2` is twice the run's half level.
fn echo_row(prof: ptr<function, array<i32, MAX_PROFILE>>, n: u32, a: u32, b: u32, level2: i32) -> f32 {
    var m = a;
    for (var r = a; r <= b; r++) {
        if ((*prof)[r] > (*prof)[m]) { m = r; }
    }
    let top = (*prof)[m];
    let is_flat = (m > 0u && (*prof)[m - 1u] >= top - FLAT_LEVELS)
        || (m + 1u < n && (*prof)[m + 1u] >= top - FLAT_LEVELS);
    if (!is_flat) {
        if (m == 0u || m + 1u >= n) { return f32(m); }
        let p0 = f32((*prof)[m - 1u]);
        let p1 = f32(top);
        let p2 = f32((*prof)[m + 1u]);
        let denom = p0 - 2.0 * p1 + p2;
        return f32(m) + clamp(0.5 * (p0 - p2) / denom, -0.5, 0.5);
    }
    let level = top - EDGE_LEVELS;
    var lead = m;
    while (lead > 0u && (*prof)[lead - 1u] >= level) { lead--; }
    var trail = m;
    while (trail + 1u < n && (*prof)[trail + 1u] >= level) { trail++; }
    var lead_at = f32(lead);
    if (lead > 0u) {
        let lo = f32((*prof)[lead - 1u]);
        let hi = f32((*prof)[lead]);
        lead_at = f32(lead) - 1.0 + (f32(level) - lo) / (hi - lo);
    }
    var trail_at = f32(trail);
    if (trail + 1u < n) {
        let hi = f32((*prof)[trail]);
        let lo = f32((*prof)[trail + 1u]);
        trail_at = f32(trail) + (hi - f32(level)) / (hi - lo);
    }
    // A comet tail follows: the half-level run goes on past the plateau, or starts again.
    let beyond = trail + u32(ceil(0.5 * mp.period));
    // ... or the plateau is still flat at the window's end (its tail, or a saturated band).
    var tail = b > beyond || trail + 1u >= n;
    let stop = min(n, b + 1u + u32(ceil(2.0 * mp.period)));
    for (var r = b + 1u; r < stop; r++) {
        if (2 * (*prof)[r] >= level2) { tail = true; }
    }
    let length = trail_at - lead_at;
    if (tail) {
        return lead_at + 0.5 * min(length, mp.period);
    }
    return lead_at + 0.5 * length;
}

// Column c's sum over rows [r0, r1].
fn rows_sum(f: u32, c: i32, r0: i32, r1: i32) -> i32 {
    var s = 0;
    for (var r = r0; r <= r1; r++) { s += pxi(f, c, r); }
    return s;
}

// src/detect/markers/centre.rs `refine` (f32 where it is float): (u, v, 1) or (0, 0, 0).
fn refine(f: u32, x: u32, y: u32) -> vec3<f32> {
    var prof: array<i32, MAX_PROFILE>;
    let h = i32(mp.height);
    let top = max(i32(y) - i32(mp.up_rows), 0);
    let bottom = min(i32(y) + i32(mp.down_rows), h - 1);
    let n = u32(bottom - top + 1);
    let box0 = u32(i32(y) - top);
    let box1 = box0 + mp.tall - 1u;
    column_sums(f, i32(x), top, n, &prof);
    let first = cap_run(&prof, n, box0, box1, mp.gap_rows);
    if (first.z == 0) { return vec3<f32>(0.0); }
    let reach = i32(mp.reach);
    var xc = i32(x) - reach;
    var best = -1;
    for (var c = i32(x) - reach; c <= i32(x) + reach; c++) {
        let s = rows_sum(f, c - 1, top + first.x, top + first.y)
            + rows_sum(f, c, top + first.x, top + first.y)
            + rows_sum(f, c + 1, top + first.x, top + first.y);
        if (s > best) { best = s; xc = c; }
    }
    column_sums(f, xc, top, n, &prof);
    let run = cap_run(&prof, n, box0, box1, mp.gap_rows);
    if (run.z == 0) { return vec3<f32>(0.0); }
    let v = f32(top) + echo_row(&prof, n, u32(run.x), u32(run.y), run.w) + mp.radius_v;

    let r0 = top + run.x;
    let r1 = top + run.y;
    var lo_s = rows_sum(f, xc - reach, r0, r1);
    var hi_s = lo_s;
    for (var c = xc - reach + 1; c <= xc + reach; c++) {
        let s = rows_sum(f, c, r0, r1);
        lo_s = min(lo_s, s);
        hi_s = max(hi_s, s);
    }
    let base = 0.5 * f32(lo_s + hi_s);
    let ru = mp.radius_u;
    var u = f32(xc);
    for (var it = 0; it < CENTRING_ROUNDS; it++) {
        let lo = u - ru;
        let hi = u + ru;
        var sw = 0.0;
        var sx = 0.0;
        for (var xx = i32(floor(lo)); xx <= i32(ceil(hi)); xx++) {
            let xf = f32(xx);
            let cover = clamp(min(xf + 0.5, hi) - max(xf - 0.5, lo), 0.0, 1.0);
            let wgt = max(f32(rows_sum(f, xx, r0, r1)) - base, 0.0) * cover;
            sw += wgt;
            sx += wgt * xf;
        }
        if (sw <= 0.0) { return vec3<f32>(0.0); }
        u = sx / sw;
    }
    return vec3<f32>(u, v, 1.0);
}

@compute @workgroup_size(256)
fn markers_select(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let f = wid.x;
    let n = mp.width * mp.height;
    let plane = f * n;
    for (var b = lid; b < BINS; b += WG) { atomicStore(&hist[b], 0u); }
    if (lid == 0u) { atomicStore(&found, 0u); peak_count = 0u; }
    workgroupBarrier();

    for (var i = lid * SAMPLE_STRIDE; i < n; i += WG * SAMPLE_STRIDE) {
        atomicAdd(&hist[bin_of(response[plane + i])], 1u);
    }
    workgroupBarrier();
    if (lid == 0u) { threshold_gl = threshold_of_histogram(); }
    let thr = workgroupUniformLoad(&threshold_gl) * mp.denominator;

    let slots = f * mp.capacity;
    for (var i = lid; i < n; i += WG) {
        if (response[plane + i] > thr) {
            let k = atomicAdd(&found, 1u);
            if (k < mp.capacity) { candidates[slots + k] = i; }
        }
    }
    storageBarrier();
    workgroupBarrier();
    if (lid == 0u) { found_total = atomicLoad(&found); }
    let total = workgroupUniformLoad(&found_total);
    let out = (mp.base + f) * OUT_WORDS;
    if (total > mp.capacity) {
        if (lid == 0u) {
            results[out] = STATUS_OVERFLOW;
            results[out + 1u] = 0u;
            results[out + 2u] = total;
            results[out + 3u] = bitcast<u32>(threshold_gl);
        }
        return;
    }

    // Greedy suppression, strongest first: each round takes the best candidate not
    // within the window of an earlier pick (as the CPU's sorted scan does).
    let limit = min(mp.peak_limit, MAX_PEAKS);
    for (var k = 0u; k < limit; k++) {
        var r_best = 0i;
        var i_best = NONE;
        for (var j = lid; j < total; j += WG) {
            let i = candidates[slots + j];
            if (i == NONE) { continue; }
            if (k > 0u) {
                let last = peak_i[k - 1u];
                // src/detect/markers/streak.rs `hides`: within sep_x columns, from
                // tall rows above the pick to sep_y below it.
                let dx = abs(i32(i % mp.width) - i32(last % mp.width));
                let dy = i32(i / mp.width) - i32(last / mp.width);
                if (u32(dx) <= mp.sep_x && dy >= -i32(mp.tall) && dy <= i32(mp.sep_y)) {
                    candidates[slots + j] = NONE;
                    continue;
                }
            }
            let r = response[plane + i];
            if (ahead(r, i, r_best, i_best)) { r_best = r; i_best = i; }
        }
        best_r[lid] = r_best;
        best_i[lid] = i_best;
        workgroupBarrier();
        for (var s = WG / 2u; s > 0u; s >>= 1u) {
            if (lid < s && ahead(best_r[lid + s], best_i[lid + s], best_r[lid], best_i[lid])) {
                best_r[lid] = best_r[lid + s];
                best_i[lid] = best_i[lid + s];
            }
            workgroupBarrier();
        }
        if (lid == 0u) {
            winner = best_i[0];
            if (winner != NONE) {
                peak_i[k] = winner;
                peak_count = k + 1u;
            }
        }
        if (workgroupUniformLoad(&winner) == NONE) { break; }
    }
    workgroupBarrier();

    let peaks = workgroupUniformLoad(&peak_count);
    if (lid < peaks) {
        let i = peak_i[lid];
        fine[lid] = refine(f, i % mp.width, i / mp.width);
    }
    workgroupBarrier();
    if (lid == 0u) {
        var m = 0u;
        var kept: array<vec2<f32>, MAX_OUT>;
        for (var k = 0u; k < peaks && m < min(mp.max_markers, MAX_OUT); k++) {
            if (fine[k].z > 0.0) {
                // src/detect/markers/mod.rs `same_ball`: a stronger detection in its window.
                var dup = false;
                for (var j = 0u; j < m; j++) {
                    let dv = fine[k].y - kept[j].y;
                    if (abs(kept[j].x - fine[k].x) <= f32(mp.sep_x)
                        && dv >= -f32(mp.tall) && dv <= f32(mp.sep_y)) { dup = true; }
                }
                if (dup) { continue; }
                kept[m] = fine[k].xy;
                let o = out + 4u + 4u * m;
                let i = peak_i[k];
                results[o] = bitcast<u32>(fine[k].x);
                results[o + 1u] = bitcast<u32>(fine[k].y);
                results[o + 2u] = bitcast<u32>(response[plane + i]);
                results[o + 3u] = i;
                m++;
            }
        }
        results[out] = STATUS_OK;
        results[out + 1u] = m;
        results[out + 2u] = total;
        results[out + 3u] = bitcast<u32>(threshold_gl);
    }
}
