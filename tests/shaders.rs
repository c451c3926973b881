//! Every shader parses and validates with naga (no GPU needed), and every Rust struct
//! that the GPU reads or writes has its WGSL twin's size and field offsets.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::Path;

use naga::valid::{Capabilities, ValidationFlags, Validator};

fn shader_files() -> Vec<std::path::PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let mut v: Vec<_> = std::fs::read_dir(&dir)
        .expect("shaders/")
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "wgsl"))
        .collect();
    v.sort();
    v
}

fn module(name: &str) -> (naga::Module, String) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("shaders")
        .join(name);
    let mut src = std::fs::read_to_string(&path).expect("shader");
    // The ORB kernels' batched entry points share orb_level.wgsl, appended as the host does.
    if name != "orb_level.wgsl" && src.contains("OrbLevel") {
        src.push_str(
            &std::fs::read_to_string(path.with_file_name("orb_level.wgsl")).expect("orb_level"),
        );
    }
    let m = naga::front::wgsl::parse_str(&src)
        .unwrap_or_else(|e| panic!("{}", e.emit_to_string_with_path(&src, name)));
    (m, src)
}

#[test]
fn every_shader_validates() {
    let files = shader_files();
    assert!(!files.is_empty());
    for path in files {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let (m, src) = module(&name);
        Validator::new(ValidationFlags::all(), Capabilities::empty())
            .validate(&m)
            .unwrap_or_else(|e| panic!("{}", e.emit_to_string_with_path(&src, &name)));
    }
}

/// (size, [(field, offset)]) of a WGSL struct as naga lays it out.
fn layout(m: &naga::Module, name: &str) -> (u32, Vec<(String, u32)>) {
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(m.to_ctx()).expect("layout");
    let (h, ty) = m
        .types
        .iter()
        .find(|(_, t)| t.name.as_deref() == Some(name))
        .unwrap_or_else(|| panic!("no struct {name}"));
    let naga::TypeInner::Struct { members, .. } = &ty.inner else {
        panic!("{name} is not a struct")
    };
    (
        layouter[h].size,
        members
            .iter()
            .map(|mb| (mb.name.clone().unwrap_or_default(), mb.offset))
            .collect(),
    )
}

macro_rules! offsets {
    ($t:ty, $($f:ident),*) => {
        vec![$(std::mem::offset_of!($t, $f) as u32),*]
    };
}

#[test]
fn pso_structs_match_their_wgsl_twins() {
    use sonocal::gpu::pso::{GpuParams, GpuProblem, GpuResult, GpuRngProbe, GpuRow};
    let (m, _) = module("pso.wgsl");
    let check = |wgsl: &str, size: usize, rust_offsets: Vec<u32>, first_of_each: &[usize]| {
        let (wsize, fields) = layout(&m, wgsl);
        assert_eq!(
            wsize as usize, size,
            "{wgsl}: WGSL size {wsize}, Rust {size}"
        );
        // Rust groups WGSL scalars into arrays: compare the offsets where a Rust field starts.
        let w: Vec<u32> = first_of_each.iter().map(|&i| fields[i].1).collect();
        assert_eq!(w, rust_offsets, "{wgsl}: field offsets");
    };
    check(
        "Params",
        std::mem::size_of::<GpuParams>(),
        offsets!(
            GpuParams,
            seed,
            particles,
            mode,
            max_iter,
            target_fitness,
            stall_iters,
            stall_rel,
            inertia,
            c1,
            c2,
            vmax_fraction,
            problems
        ),
        &[0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11],
    );
    // Row: s0..s5 t0..t2 c q0..q2 bbar wsum pad
    check(
        "Row",
        std::mem::size_of::<GpuRow>(),
        offsets!(GpuRow, s, t, c, q, bbar, wsum, pad),
        &[0, 6, 9, 10, 13, 14, 15],
    );
    check(
        "Problem",
        std::mem::size_of::<GpuProblem>(),
        offsets!(GpuProblem, rows, phase_key, pad),
        &[0, 1, 2],
    );
    check(
        "SwarmOut",
        std::mem::size_of::<GpuResult>(),
        offsets!(GpuResult, params, fitness, iterations, stop, pad),
        &[0, 4, 5, 6, 7],
    );
    check(
        "RngProbe",
        std::mem::size_of::<GpuRngProbe>(),
        offsets!(GpuRngProbe, seed, phase, count, pad),
        &[0, 1, 2, 3],
    );
}

#[test]
fn fast_structs_match_their_wgsl_twins() {
    use sonocal::gpu::fast::GpuFastParams;
    let (m, _) = module("fast.wgsl");
    let (size, fields) = layout(&m, "FastParams");
    assert_eq!(size as usize, std::mem::size_of::<GpuFastParams>());
    let w: Vec<u32> = fields.iter().map(|f| f.1).collect();
    assert_eq!(
        w,
        offsets!(
            GpuFastParams,
            width,
            height,
            threshold,
            capacity,
            x0,
            y0,
            x1,
            y1
        )
    );
}

#[test]
fn pyramid_structs_match_their_wgsl_twins() {
    use sonocal::gpu::pyramid::GpuResizeParams;
    let (m, _) = module("pyramid.wgsl");
    let (size, fields) = layout(&m, "ResizeParams");
    assert_eq!(size as usize, std::mem::size_of::<GpuResizeParams>());
    let w: Vec<u32> = fields.iter().map(|f| f.1).collect();
    assert_eq!(
        w,
        offsets!(
            GpuResizeParams,
            src_width,
            src_height,
            dst_width,
            dst_height
        )
    );
}

#[test]
fn harris_structs_match_their_wgsl_twins() {
    use sonocal::gpu::points::GpuPointParams as GpuHarrisParams;
    let (m, _) = module("harris.wgsl");
    let (size, fields) = layout(&m, "HarrisParams");
    assert_eq!(size as usize, std::mem::size_of::<GpuHarrisParams>());
    let w: Vec<u32> = fields.iter().map(|f| f.1).collect();
    assert_eq!(w, offsets!(GpuHarrisParams, width, height, count, pad));
}

#[test]
fn orient_structs_match_their_wgsl_twins() {
    use sonocal::gpu::points::GpuPointParams as GpuOrientParams;
    let (m, _) = module("orient.wgsl");
    let (size, fields) = layout(&m, "OrientParams");
    assert_eq!(size as usize, std::mem::size_of::<GpuOrientParams>());
    let w: Vec<u32> = fields.iter().map(|f| f.1).collect();
    assert_eq!(w, offsets!(GpuOrientParams, width, height, count, pad));
}

#[test]
fn brief_structs_match_their_wgsl_twins() {
    use sonocal::gpu::brief::{GpuBriefParams, GpuBriefPoint};
    let (m, _) = module("brief.wgsl");
    let (size, fields) = layout(&m, "BriefParams");
    assert_eq!(size as usize, std::mem::size_of::<GpuBriefParams>());
    let w: Vec<u32> = fields.iter().map(|f| f.1).collect();
    assert_eq!(w, vec![0, 4, 8, 12, 16, 32]);
    assert_eq!(std::mem::offset_of!(GpuBriefParams, taps), 16);
    let (size, fields) = layout(&m, "BriefPoint");
    assert_eq!(size as usize, std::mem::size_of::<GpuBriefPoint>());
    let w: Vec<u32> = fields.iter().map(|f| f.1).collect();
    assert_eq!(w, offsets!(GpuBriefPoint, x, y, cos_a, sin_a));
}

#[test]
fn markers_structs_match_their_wgsl_twins() {
    use sonocal::gpu::markers::GpuMarkerParams;
    let (m, src) = module("markers.wgsl");
    let (size, fields) = layout(&m, "MarkerParams");
    assert_eq!(size as usize, std::mem::size_of::<GpuMarkerParams>());
    let w: Vec<u32> = fields.iter().map(|f| f.1).collect();
    assert_eq!(
        w,
        offsets!(
            GpuMarkerParams,
            width,
            height,
            frames,
            base,
            words_per_frame,
            capacity,
            half,
            gap,
            flank,
            tall,
            lift,
            sep_x,
            sep_y,
            centre_n,
            flank_n,
            denominator,
            min_contrast,
            peak_limit,
            max_markers,
            up_rows,
            down_rows,
            gap_rows,
            reach,
            radius_u,
            radius_v,
            period,
            pad0
        )
    );
    // The constants the host reads the results with.
    use sonocal::gpu::markers::{MAX_OUT, MAX_PEAKS, OUT_WORDS};
    for (name, value) in [
        ("MAX_OUT", MAX_OUT),
        ("OUT_WORDS", OUT_WORDS),
        ("MAX_PEAKS", MAX_PEAKS),
    ] {
        assert!(
            src.contains(&format!("const {name}: u32 = {value}u;")),
            "markers.wgsl {name} is not {value}"
        );
    }
    let stride = format!(
        "const SAMPLE_STRIDE: u32 = {}u;",
        sonocal::detect::markers::SAMPLE_STRIDE
    );
    assert!(
        src.contains(&stride),
        "SAMPLE_STRIDE differs from the CPU's"
    );
    let scale = format!(
        "const MAD_SCALE_E4: i32 = {};",
        sonocal::detect::markers::MAD_SCALE_E4
    );
    assert!(src.contains(&scale), "MAD_SCALE_E4 differs from the CPU's");
    use sonocal::detect::markers::{CENTRING_ROUNDS, EDGE_LEVELS, FLAT_LEVELS};
    for (line, what) in [
        (
            format!("const FLAT_LEVELS: i32 = {FLAT_LEVELS};"),
            "FLAT_LEVELS",
        ),
        (
            format!("const EDGE_LEVELS: i32 = {EDGE_LEVELS};"),
            "EDGE_LEVELS",
        ),
        (
            format!("const CENTRING_ROUNDS: i32 = {CENTRING_ROUNDS};"),
            "CENTRING_ROUNDS",
        ),
        (
            format!(
                "const MAX_PROFILE: u32 = {}u;",
                sonocal::gpu::markers::MAX_PROFILE
            ),
            "MAX_PROFILE",
        ),
    ] {
        assert!(src.contains(&line), "{what} differs from the CPU's");
    }
}

#[test]
fn orb_batch_structs_match_their_wgsl_twins() {
    use sonocal::gpu::orb::{GpuImage, GpuOrbLevel};
    let (m, _) = module("orb_level.wgsl");
    let (size, fields) = layout(&m, "OrbLevel");
    assert_eq!(size as usize, std::mem::size_of::<GpuOrbLevel>());
    let w: Vec<u32> = fields.iter().map(|f| f.1).collect();
    assert_eq!(
        w,
        offsets!(
            GpuOrbLevel,
            frames,
            frame_words,
            level,
            threshold,
            width,
            height,
            offset,
            src_offset,
            src_width,
            src_height,
            quota,
            list_per_frame,
            list_base,
            capacity,
            kept_per_frame,
            kept_base,
            kept_capacity,
            x0,
            y0,
            x1,
            y1,
            xtab_base,
            ytab_base,
            score_stride
        )
    );
    let (m, _) = module("brief.wgsl");
    let (size, fields) = layout(&m, "Image");
    assert_eq!(size as usize, std::mem::size_of::<GpuImage>());
    let w: Vec<u32> = fields.iter().map(|f| f.1).collect();
    assert_eq!(w, offsets!(GpuImage, base, width));
}
