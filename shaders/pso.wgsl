// The particle swarm of SPEC §5 for every phase at once: one workgroup per phase, the
// whole iteration loop inside. CPU twin: src/solve/pso.rs (solve_phase) and
// src/solve/fitness.rs (sincos_f32, quaternion_f32, row_fitness); Rust twins of the
// structs: src/gpu/pso.rs (GpuParams, GpuRow, GpuProblem, GpuResult).
// Constants: PSO_WORKGROUP = src/gpu/pso.rs PSO_WORKGROUP; bounds = src/solve/pso.rs bounds().

const PSO_WORKGROUP: u32 = 64u;
const PI: f32 = 3.14159265358979;
const INF: f32 = 3.0e38;

struct Params {
    seed: u32,
    particles: u32,
    // 0 = paper (θ, x, y, z), 1 = unit (rotation vector).
    mode: u32,
    max_iter: u32,
    target_fitness: f32,
    stall_iters: u32,
    stall_rel: f32,
    inertia: f32,
    c1: f32,
    c2: f32,
    vmax_fraction: f32,
    problems: u32,
}

// One residual component's centred moments (src/solve/fitness.rs RowMoments).
struct Row {
    s0: f32, s1: f32, s2: f32, s3: f32, s4: f32, s5: f32,
    t0: f32, t1: f32, t2: f32,
    c: f32,
    q0: f32, q1: f32, q2: f32,
    bbar: f32,
    wsum: f32,
    pad: f32,
}

struct Problem {
    rows: array<Row, 3>,
    phase_key: u32,
    pad0: u32, pad1: u32, pad2: u32,
}

struct SwarmOut {
    p0: f32, p1: f32, p2: f32, p3: f32,
    fitness: f32,
    iterations: u32,
    // 0 = target, 1 = max_iter, 2 = stagnation (src/solve/pso.rs StopRule order).
    stop: u32,
    pad: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> problems: array<Problem>;
@group(0) @binding(2) var<storage, read_write> results: array<SwarmOut>;

// Jarzynski & Olano's PCG hash (src/rng.rs pcg_hash).
fn pcg_hash(v: u32) -> u32 {
    let state = v * 747796405u + 2891336453u;
    let word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

fn unit_of(h: u32) -> f32 {
    return f32(h >> 8u) * (1.0 / 16777216.0);
}

// src/solve/pso.rs draw(): the phase's part of the hash (key) already taken.
fn draw(key: u32, particle: u32, iteration: u32, dimension: u32) -> f32 {
    return unit_of(pcg_hash(pcg_hash(pcg_hash(key ^ particle) ^ iteration) ^ dimension));
}

// src/solve/fitness.rs sincos_f32.
fn sincos(x: f32) -> vec2<f32> {
    let k = round(x * 0.63661977236758134);
    let r = ((x - k * 1.5703125) - k * 4.837513e-4) - k * 7.54979e-8;
    let z = r * r;
    let sin_r = ((-1.9515296e-4 * z + 8.332161e-3) * z - 1.6666655e-1) * z * r + r;
    let cos_r = ((2.4433157e-5 * z - 1.3887316e-3) * z + 4.1666646e-2) * z * z - 0.5 * z + 1.0;
    let q = i32(k) & 3;
    var s = select(cos_r, sin_r, (q & 1) == 0);
    var c = select(sin_r, cos_r, (q & 1) == 0);
    s = select(-s, s, (q & 2) == 0);
    c = select(-c, c, ((q + 1) & 2) == 0);
    return vec2<f32>(s, c);
}

// src/solve/fitness.rs quaternion_f32: (w, a, b, c).
fn quaternion(p: vec4<f32>) -> vec4<f32> {
    if (params.mode == 0u) {
        let sc = sincos(0.5 * p.x);
        return vec4<f32>(sc.y, p.y * sc.x, p.z * sc.x, p.w * sc.x);
    }
    let theta = sqrt(p.x * p.x + p.y * p.y + p.z * p.z);
    let sc = sincos(0.5 * theta);
    let k = select(0.5, sc.x / theta, theta > 1e-4);
    return vec4<f32>(sc.y, p.x * k, p.y * k, p.z * k);
}

fn row_fitness(r: vec3<f32>, m: Row) -> f32 {
    let quad = r.x * (r.x * m.s0 + 2.0 * (r.y * m.s1 + r.z * m.s2)) + r.y * (r.y * m.s3 + 2.0 * r.z * m.s4) + r.z * r.z * m.s5;
    let lin = r.x * m.t0 + r.y * m.t1 + r.z * m.t2;
    let centred = max(quad - 2.0 * lin + m.c, 0.0);
    let e = r.x * m.q0 + r.y * m.q1 + r.z * m.q2 - m.bbar;
    return centred + m.wsum * e * e;
}

fn fitness(p: vec4<f32>, prob: ptr<function, Problem>) -> f32 {
    let q = quaternion(p);
    let w = q.x;
    let a = q.y;
    let b = q.z;
    let c = q.w;
    let r0 = vec3<f32>(1.0 - 2.0 * (b * b + c * c), 2.0 * (a * b - c * w), 2.0 * (a * c + b * w));
    let r1 = vec3<f32>(2.0 * (a * b + c * w), 1.0 - 2.0 * (a * a + c * c), 2.0 * (b * c - a * w));
    let r2 = vec3<f32>(2.0 * (a * c - b * w), 2.0 * (b * c + a * w), 1.0 - 2.0 * (a * a + b * b));
    let f0 = row_fitness(r0, (*prob).rows[0]);
    let f1 = row_fitness(r1, (*prob).rows[1]);
    let f2 = row_fitness(r2, (*prob).rows[2]);
    return (f0 + f1) + f2;
}

var<workgroup> red_f: array<f32, PSO_WORKGROUP>;
var<workgroup> red_i: array<u32, PSO_WORKGROUP>;
var<workgroup> gbest: vec4<f32>;
var<workgroup> gfit: f32;
var<workgroup> gindex: u32;
var<workgroup> done: u32;

// Deterministic argmin over the workgroup: lowest fitness, lowest index on ties.
fn argmin(lane: u32, f: f32) {
    red_f[lane] = select(f, INF, f != f);
    red_i[lane] = lane;
    workgroupBarrier();
    var width = PSO_WORKGROUP / 2u;
    loop {
        if (width == 0u) { break; }
        if (lane < width) {
            let fo = red_f[lane + width];
            let io = red_i[lane + width];
            let fm = red_f[lane];
            let im = red_i[lane];
            if (fo < fm || (fo == fm && io < im)) {
                red_f[lane] = fo;
                red_i[lane] = io;
            }
        }
        workgroupBarrier();
        width = width / 2u;
    }
}

@compute @workgroup_size(64)
fn swarm(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lane: u32) {
    let pi = wg.x;
    if (pi >= params.problems) {
        return;
    }
    var prob = problems[pi];
    let n = params.particles;
    let in_swarm = lane < n;
    let dims = select(3u, 4u, params.mode == 0u);
    var lo = vec4<f32>(-PI, -PI, -PI, 0.0);
    var hi = vec4<f32>(PI, PI, PI, 0.0);
    if (params.mode == 0u) {
        lo = vec4<f32>(0.0, 0.0, 0.0, 0.0);
        hi = vec4<f32>(PI, 1.0, 1.0, 1.0);
    }
    let vmax = params.vmax_fraction * (hi - lo);
    let key = pcg_hash(pcg_hash(params.seed) ^ prob.phase_key);

    var x = vec4<f32>(0.0);
    for (var d = 0u; d < dims; d++) {
        x[d] = lo[d] + draw(key, lane, 0u, d) * (hi[d] - lo[d]);
    }
    var v = vec4<f32>(0.0);
    var pbest = x;
    var pfit = select(INF, fitness(x, &prob), in_swarm);

    argmin(lane, pfit);
    if (lane == 0u) {
        gindex = red_i[0];
        gfit = red_f[0];
    }
    workgroupBarrier();
    if (lane == gindex) {
        gbest = pbest;
    }
    workgroupBarrier();

    var stall_ref = gfit;
    var stall_count = 0u;
    var iterations = 0u;
    var stop = 0u;
    if (lane == 0u) {
        done = select(0u, 1u, gfit <= params.target_fitness);
    }
    loop {
        if (workgroupUniformLoad(&done) != 0u) { break; }
        iterations += 1u;
        let s = iterations;
        let g = gbest;
        for (var d = 0u; d < dims; d++) {
            let r1 = draw(key, lane, s, 2u * d);
            let r2 = draw(key, lane, s, 2u * d + 1u);
            var vel = params.inertia * v[d] + params.c1 * r1 * (pbest[d] - x[d]) + params.c2 * r2 * (g[d] - x[d]);
            vel = min(max(vel, -vmax[d]), vmax[d]);
            let pos = x[d] + vel;
            let out = pos < lo[d] || pos > hi[d];
            x[d] = min(max(pos, lo[d]), hi[d]);
            v[d] = select(vel, 0.0, out);
        }
        if (in_swarm) {
            let f = fitness(x, &prob);
            if (f < pfit) {
                pfit = f;
                pbest = x;
            }
        }
        workgroupBarrier();
        argmin(lane, pfit);
        if (lane == 0u) {
            gindex = red_i[0];
            gfit = red_f[0];
        }
        workgroupBarrier();
        if (lane == gindex) {
            gbest = pbest;
        }
        let best = gfit;
        // Every lane keeps the same stall state (best is the same for all).
        var finished = 0u;
        if (best <= params.target_fitness) {
            stop = 0u;
            finished = 1u;
        } else {
            if (best < stall_ref - params.stall_rel * stall_ref) {
                stall_ref = best;
                stall_count = 0u;
            } else {
                stall_count += 1u;
                if (stall_count >= params.stall_iters) {
                    stop = 2u;
                    finished = 1u;
                }
            }
            if (finished == 0u && s >= params.max_iter) {
                stop = 1u;
                finished = 1u;
            }
        }
        workgroupBarrier();
        if (lane == 0u) {
            done = finished;
        }
    }
    workgroupBarrier();
    if (lane == 0u) {
        let p = gbest;
        results[pi] = SwarmOut(p.x, p.y, p.z, p.w, gfit, iterations, stop, 0u);
    }
}

// The swarm's random numbers, for the parity test: out[i] = draw for coordinates i.
struct RngProbe {
    seed: u32,
    phase: u32,
    count: u32,
    pad: u32,
}
@group(0) @binding(3) var<uniform> probe: RngProbe;
@group(0) @binding(4) var<storage, read_write> probe_out: array<f32>;

@compute @workgroup_size(64)
fn rng_probe(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if (i >= probe.count) { return; }
    // i encodes (particle, iteration, dimension) = (i % 64, (i / 64) % 16, i / 1024).
    let key = pcg_hash(pcg_hash(probe.seed) ^ probe.phase);
    probe_out[i] = draw(key, i % 64u, (i / 64u) % 16u, i / 1024u);
}
