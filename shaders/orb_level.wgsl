
// ---- orb_level.wgsl, appended to the ORB kernels' sources by the host (src/gpu/orb/
// OrbLevel is its Rust twin): one pyramid level of a batch of frames, for the `*_batch`
// entry points. Each frame's levels sit one after another in one word-packed buffer.
struct OrbLevel {
    // Frames in this dispatch, and the words between one frame's levels and the next's.
    frames: u32,
    frame_words: u32,
    level: u32,
    threshold: u32,
    width: u32,
    height: u32,
    // This level's and the previous level's first word within a frame.
    offset: u32,
    src_offset: u32,
    src_width: u32,
    src_height: u32,
    quota: u32,
    // List entries per frame (all levels), this level's first entry and its capacity.
    list_per_frame: u32,
    list_base: u32,
    capacity: u32,
    // Kept keypoints: entries per frame, this level's first, its capacity.
    kept_per_frame: u32,
    kept_base: u32,
    kept_capacity: u32,
    // FAST's scan rectangle [x0, x1) × [y0, y1).
    x0: u32,
    y0: u32,
    x1: u32,
    y1: u32,
    // First entry of this level's resize tables; score words per frame.
    xtab_base: u32,
    ytab_base: u32,
    score_stride: u32,
}

// Counters per frame and level: corners after FAST, after the score cut, kept.
const STAGE_CORNERS: u32 = 0u;
const STAGE_SCORED: u32 = 1u;
const STAGE_KEPT: u32 = 2u;
const LEVELS: u32 = 8u;

fn counter(stage: u32, f: u32, level: u32, frames: u32) -> u32 {
    return (stage * frames + f) * LEVELS + level;
}
