//! The paper's printed worked example (§6.1–6.4, Tables 1–2; erratum E4, docs/model.md), run as
//! printed under both readings of α, reporting what it actually yields.

use nalgebra::Vector3;

use crate::geometry::{bracket_point, image_to_bracket, ImageGeometry, Pose, RotationMode};
use crate::rng::fold_seed;
use crate::solve::fitness::fitness_f64;
use crate::solve::{
    self, FitnessMode, MarkerObservation, PhaseSolution, SolverConfig, SwarmConfig,
};

/// Table 1: breast-frame marker positions (mm), C1 then C2.
pub const TABLE1: [[[f64; 3]; 4]; 2] = [
    [
        [82.0, 0.0, 41.0],
        [74.0, 0.0, 33.0],
        [66.0, 0.0, 25.0],
        [58.0, 0.0, 17.0],
    ],
    [
        [0.0, 82.0, 41.0],
        [0.0, 74.0, 33.0],
        [0.0, 66.0, 25.0],
        [0.0, 58.0, 17.0],
    ],
];
/// Table 2: marker pixel positions, C1 then C2.
pub const TABLE2: [[[f64; 2]; 4]; 2] = [
    [[62.0, 103.0], [144.0, 82.0], [232.0, 79.0], [319.0, 75.0]],
    [[66.0, 72.0], [135.0, 64.0], [213.0, 61.0], [302.0, 59.0]],
];
/// §6.1: the two NDI probe poses `(w, a, b, c, x, y, z)`.
pub const NDI_POSES: [[f64; 7]; 2] = [
    [0.5822, -0.3791, 0.7014, 0.1651, 224.74, -206.98, -2230.78],
    [0.4582, -0.6413, 0.4758, 0.3966, 237.19, -161.36, -2213.42],
];
/// §6.1: the bracket origin in tracker coordinates (mm).
pub const BRACKET: [f64; 3] = [277.31, -235.02, -2217.08];
/// §4: `T_M'^M` translation (mm).
pub const T0: [f64; 3] = [0.0, 100.0, 30.0];
/// §6.4: the printed solution B = (θ, x, y, z).
pub const PRINTED_B: [f64; 4] = [0.125_663_706_143_591_74, 0.052, 0.044, 0.011]; // 7.2° in rad
/// The paper's α = β and origin shift.
pub const ALPHA: f64 = 0.1148;
pub const ORIGIN_PX: f64 = 19.0;
/// The paper gives p ∈ [8, 10]; the midpoint.
pub const PROBE_THICKNESS_MM: f64 = 9.0;

/// One reading of α.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AlphaReading {
    /// α = 0.1148 is millimetres per pixel (erratum E2).
    MmPerPx,
    /// α = 0.1148 pixels per millimetre, as printed (`−1/α = −8.71` mm per pixel).
    PxPerMm,
}

impl AlphaReading {
    pub fn mm_per_px(self) -> f64 {
        match self {
            AlphaReading::MmPerPx => ALPHA,
            AlphaReading::PxPerMm => 1.0 / ALPHA,
        }
    }

    pub fn label(self) -> &'static str {
        match self {
            AlphaReading::MmPerPx => "α = 0.1148 mm/px (erratum E2, docs/model.md)",
            AlphaReading::PxPerMm => "α = 0.1148 px/mm (as printed: 8.71 mm/px)",
        }
    }
}

/// The example's eight marker observations under one reading.
pub fn observations(reading: AlphaReading) -> Vec<MarkerObservation> {
    let k = reading.mm_per_px();
    let g = ImageGeometry::paper(640, 480, [k, k], [ORIGIN_PX, ORIGIN_PX], PROBE_THICKNESS_MM);
    let t0 = Vector3::from(T0);
    let mut obs = Vec::new();
    for s in 0..2 {
        let p = NDI_POSES[s];
        let pose = Pose::from_ndi([p[0], p[1], p[2], p[3]], [p[4], p[5], p[6]]);
        let itb = image_to_bracket(&g, &pose, &crate::geometry::Bracket::Origin(BRACKET));
        for i in 0..4 {
            let [u, v] = TABLE2[s][i];
            obs.push(MarkerObservation {
                curve: s as u8 + 1,
                index: i as u8,
                q: bracket_point(&itb, &g, u, v),
                b: Vector3::from(TABLE1[s][i]) - t0,
            });
        }
    }
    obs
}

/// What one reading and solver setting yields.
#[derive(Debug, Clone)]
pub struct ExampleRun {
    pub reading: AlphaReading,
    pub rotation: RotationMode,
    pub fitness: FitnessMode,
    /// F at the printed B (paper rotation only).
    pub fitness_at_printed_b: Option<f64>,
    pub solution: PhaseSolution,
}

pub fn run(
    reading: AlphaReading,
    rotation: RotationMode,
    fitness: FitnessMode,
    seed: u64,
) -> Option<ExampleRun> {
    let obs = observations(reading);
    let config = SolverConfig {
        rotation,
        fitness,
        swarm: SwarmConfig::default(),
        refine: true,
        seed: fold_seed(seed),
    };
    let solution = solve::solve(&config, 0, &obs)?;
    let fitness_at_printed_b =
        (rotation == RotationMode::Paper).then(|| fitness_f64(rotation, fitness, &PRINTED_B, &obs));
    Some(ExampleRun {
        reading,
        rotation,
        fitness,
        fitness_at_printed_b,
        solution,
    })
}

/// Every combination the `paper` command reports.
pub fn run_all(seed: u64) -> Vec<ExampleRun> {
    let mut out = Vec::new();
    for reading in [AlphaReading::MmPerPx, AlphaReading::PxPerMm] {
        for (rotation, fitness) in [
            (RotationMode::Paper, FitnessMode::Paper),
            (RotationMode::Unit, FitnessMode::Paper),
            (RotationMode::Unit, FitnessMode::Full),
        ] {
            out.extend(run(reading, rotation, fitness, seed));
        }
    }
    out
}
