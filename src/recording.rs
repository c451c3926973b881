//! The in-memory dataset (docs/formats.md): geometry, frames, tracker samples, optional truth.

use std::path::PathBuf;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::geometry::{Bracket, ImageGeometry, Pose};
use crate::image::GrayImage;

/// Default largest gap between the two tracker samples a frame's pose is
/// interpolated from (`max_pose_gap_s` in dataset.json overrides it).
pub const DEFAULT_MAX_POSE_GAP_S: f64 = 0.1;

/// What dataset.json says of the lag it gives (docs/formats.md, docs/estimation.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LagKnown {
    /// No `tracker_lag_s`: the lag was not measured. Where the recording cannot fix it,
    /// every lag the data do not exclude is carried by the phases' regions.
    Unknown,
    /// `tracker_lag_s` alone: a measured lag, taken as exact.
    Given,
    /// `tracker_lag_s` with `tracker_lag_ci95_s`: the measured lag's 95 % interval (s, the
    /// same convention as `tracker_lag_s`).
    Within([f64; 2]),
}

impl LagKnown {
    /// The same knowledge of a lag once `shift` (s) of it is applied to the timestamps.
    pub fn shifted(self, shift: f64) -> Self {
        match self {
            LagKnown::Within([lo, hi]) => LagKnown::Within([lo - shift, hi - shift]),
            k => k,
        }
    }
}

/// `dataset.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetMeta {
    pub image: ImageGeometry,
    /// `T_R^M'`: eq. 4's bracket origin, or a rigid `tracker_to_bracket` matrix.
    pub bracket: Bracket,
    pub bracket_to_breast_translation_mm: [f64; 3],
    /// Known breast-frame marker positions: `[C1, C2]`, marker 1 first.
    pub markers_mm: [Vec<[f64; 3]>; 2],
    pub fps: f64,
    pub frames_per_cycle: u32,
    pub max_pose_gap_s: f64,
    /// The markers' ball radius, mm (`ball_radius_mm`, default
    /// [`DEFAULT_BALL_RADIUS_MM`]): the detector's box sizes and the echo-to-centre
    /// step come from it.
    pub ball_radius_mm: f64,
    /// A measured lag, s (`tracker_lag_s`, default 0): how late the frames' timestamps are
    /// against the tracker's clock. A frame stamped `t` takes the tracker's pose at
    /// `t − tracker_lag_s`; an estimate looks for what remains around it.
    pub tracker_lag_s: f64,
    /// How well `tracker_lag_s` is known (its presence, `tracker_lag_ci95_s`): what a
    /// calibration's regions take for a lag the recording itself cannot fix.
    pub tracker_lag_known: LagKnown,
    /// The name of the transform a sequence file's probe pose is read from (`probe_transform`,
    /// default `ProbeToTracker`; e.g. `ProbeToReference`): the frame it maps into is the one
    /// `bracket` is given in.
    pub probe_transform: String,
    /// The two curves' PLUS recordings, read in place (`recordings`): `[curve 1, curve 2]`.
    /// `None` for a folder with frames.csv and poses.csv.
    pub recordings: Option<[Recording; 2]>,
    /// How a frame's breath phase is found (`breathing.phase`, default `index`).
    pub breathing: PhaseRule,
}

/// How frames are given their breath phase (dataset.json `breathing`; docs/formats.md,
/// "Breathing").
#[derive(Debug, Clone, PartialEq, Default)]
pub enum PhaseRule {
    /// The paper's rule: phase = frame mod `frames_per_cycle`, cycle = frame div it.
    #[default]
    Index,
    /// Breaths found in the recording itself: the markers' motion in the bracket frame.
    Motion,
    /// Breaths found in a breathing signal (a belt, a force sensor): `breathing.csv`'s
    /// `timestamp_s,value` rows, on the frames' clock.
    Signal {
        /// The file it was read from, relative to the dataset folder.
        file: PathBuf,
        /// `[timestamp_s, value]`, strictly increasing in time.
        samples: Arc<Vec<[f64; 2]>>,
    },
}

impl PhaseRule {
    pub fn name(&self) -> &'static str {
        match self {
            PhaseRule::Index => "index",
            PhaseRule::Motion => "motion",
            PhaseRule::Signal { .. } => "signal",
        }
    }
}

/// One curve's recording (dataset.json `recordings`): a tracked sequence file, or PLUS's
/// separate video and tracker files. Paths are relative to the dataset folder, inside it.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    /// The frames (and, without `tracker`, each frame's probe pose).
    pub video: PathBuf,
    /// Every tracker sample, when the tracker was recorded on its own.
    pub tracker: Option<PathBuf>,
}

/// The transform a PLUS recording's probe pose is read from unless dataset.json names another.
pub const DEFAULT_PROBE_TRANSFORM: &str = "ProbeToTracker";

/// The paper's 2 mm steel balls.
pub const DEFAULT_BALL_RADIUS_MM: f64 = 1.0;
/// The largest ball radius `dataset.json` may give (mm).
pub const MAX_BALL_RADIUS_MM: f64 = 10.0;

impl DatasetMeta {
    /// The paper's setting (Tables 1–2, §4, §6.1): 640×480, 0.1148 mm/px, origin (19, 19),
    /// p = 9 mm, bracket at (277.31, −235.02, −2217.08), t0 = (0, 100, 30), 30 fps, 90 frames.
    pub fn paper_default() -> Self {
        DatasetMeta {
            image: ImageGeometry::paper(640, 480, [0.1148, 0.1148], [19.0, 19.0], 9.0),
            bracket: Bracket::Origin([277.31, -235.02, -2217.08]),
            bracket_to_breast_translation_mm: [0.0, 100.0, 30.0],
            markers_mm: [
                vec![
                    [82.0, 0.0, 41.0],
                    [74.0, 0.0, 33.0],
                    [66.0, 0.0, 25.0],
                    [58.0, 0.0, 17.0],
                ],
                vec![
                    [0.0, 82.0, 41.0],
                    [0.0, 74.0, 33.0],
                    [0.0, 66.0, 25.0],
                    [0.0, 58.0, 17.0],
                ],
            ],
            fps: 30.0,
            frames_per_cycle: 90,
            max_pose_gap_s: DEFAULT_MAX_POSE_GAP_S,
            ball_radius_mm: DEFAULT_BALL_RADIUS_MM,
            tracker_lag_s: 0.0,
            tracker_lag_known: LagKnown::Unknown,
            probe_transform: DEFAULT_PROBE_TRANSFORM.to_string(),
            recordings: None,
            breathing: PhaseRule::Index,
        }
    }

    /// The tracker's time of a frame stamped `t` (frame clock): `t − tracker_lag_s` on the
    /// nanosecond grid (`t` itself when no lag is given).
    pub fn tracker_time(&self, t: f64) -> f64 {
        if self.tracker_lag_s == 0.0 {
            t
        } else {
            whole_ns(t - self.tracker_lag_s)
        }
    }

    pub fn markers(&self, sequence: u8) -> &[[f64; 3]] {
        &self.markers_mm[(sequence as usize).saturating_sub(1).min(1)]
    }
}

/// Where a frame's pixels are.
#[derive(Debug, Clone)]
pub enum FrameSource {
    /// A PNG file (already checked to exist).
    File(PathBuf),
    /// Pixels held in memory (simulated data handed straight to the engine).
    Memory(Arc<GrayImage>),
    /// Frame `index` of a sequence file read in place (a PLUS recording named in
    /// dataset.json's `recordings`): inflated when asked for, never held whole.
    Sequence {
        file: Arc<crate::io::mha::SequenceFrames>,
        index: usize,
    },
}

/// One row of `frames.csv`.
#[derive(Debug, Clone)]
pub struct FrameEntry {
    /// 1 (I1, curve C1) or 2 (I2, curve C2).
    pub sequence: u8,
    pub frame: u32,
    pub timestamp_s: f64,
    pub source: FrameSource,
    /// 1-based line in frames.csv (0 for in-memory data).
    pub line: usize,
}

/// One row of `poses.csv`: probe-to-tracker at a tracker timestamp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSample {
    pub timestamp_s: f64,
    /// `Pose::from_ndi(ndi_quaternion, translation)`.
    pub pose: Pose,
    /// The quaternion `(w, x, y, z)` as the tracker gave it, before normalising: what is
    /// written back and published live, so that every reader normalises the same numbers.
    pub ndi_quaternion: [f64; 4],
    pub line: usize,
}

/// `truth.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    pub phases: Vec<TruthPhase>,
    /// Per sequence ("1", "2"), per frame, the ball centres' pixel positions, marker 1 first.
    pub markers_px: std::collections::BTreeMap<String, Vec<Vec<[f64; 2]>>>,
    /// Per sequence ("1", "2"), per frame, the breast's true rotation (rotation vector of
    /// `T_M'^M`'s rotation, rad): a simulation of irregular breaths has it, and a phase is
    /// then judged against the mean of its frames' (absent: `phases` is the truth).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub frame_rotations: std::collections::BTreeMap<String, Vec<[f64; 3]>>,
    /// How late the frames' timestamps are against the tracker's clock, s (a simulated
    /// rig's lag; absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lag_s: Option<f64>,
    /// The simulated rig's echo: where the near-surface echo really is and how it was
    /// drawn (absent for other data).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub echo: Option<EchoTruth>,
}

/// What a simulated dataset's echo really is (`truth.json`'s `echo`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EchoTruth {
    /// The balls' true radius, mm (may differ from `dataset.json`'s nominal one).
    pub ball_radius_mm: f64,
    /// Depth from the near-surface echo's envelope peak (on the ball's axis, noise-free,
    /// before log compression and clipping) down to the ball's centre, mm.
    pub echo_to_centre_mm: f64,
    /// The axial echo-to-centre offset an estimator should find:
    /// `echo_to_centre_mm − dataset.json's ball_radius_mm`.
    pub offset_mm: f64,
    /// The echo model's parameters, as the simulator was given them.
    pub model: serde_json::Value,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthPhase {
    pub cycle: u32,
    pub phase: u32,
    pub rotation_vector: [f64; 3],
}

impl Truth {
    pub fn rotation(&self, cycle: u32, phase: u32) -> Option<[f64; 3]> {
        self.phases
            .iter()
            .find(|p| p.cycle == cycle && p.phase == phase)
            .map(|p| p.rotation_vector)
    }

    /// A frame's true rotation vector, when the truth has every frame's.
    pub fn frame_rotation(&self, sequence: u8, frame: u32) -> Option<[f64; 3]> {
        self.frame_rotations
            .get(&sequence.to_string())?
            .get(frame as usize)
            .copied()
    }

    pub fn markers(&self, sequence: u8, frame: u32) -> Option<&[[f64; 2]]> {
        self.markers_px
            .get(&sequence.to_string())?
            .get(frame as usize)
            .map(|v| v.as_slice())
    }

    /// Whether this truth fits the dataset it came with: sequences "1" and "2" only,
    /// every frame's markers present (as many as the geometry has for that curve, finite),
    /// one finite rotation per phase at most, within the cycle. A truth of the wrong shape
    /// would make every error against it meaningless, so it is refused, not ignored.
    pub fn check(&self, meta: &DatasetMeta, frames: &[FrameEntry]) -> Result<(), String> {
        for key in self.markers_px.keys() {
            if key != "1" && key != "2" {
                return Err(format!(
                    "markers_px has sequence {}; only \"1\" and \"2\" exist",
                    crate::error::shown(key)
                ));
            }
        }
        for f in frames {
            let want = meta.markers(f.sequence).len();
            let Some(m) = self.markers(f.sequence, f.frame) else {
                return Err(format!(
                    "markers_px has no entry for sequence {} frame {}",
                    f.sequence, f.frame
                ));
            };
            if m.len() != want {
                return Err(format!(
                    "markers_px[\"{}\"][{}] has {} markers; dataset.json has {want} on that curve",
                    f.sequence,
                    f.frame,
                    m.len()
                ));
            }
            if m.iter().flatten().any(|v| !v.is_finite()) {
                return Err(format!(
                    "markers_px[\"{}\"][{}] holds a number that is not finite",
                    f.sequence, f.frame
                ));
            }
        }
        for (key, list) in &self.frame_rotations {
            if key != "1" && key != "2" {
                return Err(format!(
                    "frame_rotations has sequence {}; only \"1\" and \"2\" exist",
                    crate::error::shown(key)
                ));
            }
            if list.iter().flatten().any(|v| !v.is_finite()) {
                return Err(format!(
                    "frame_rotations[\"{key}\"] holds a number that is not finite"
                ));
            }
        }
        if !self.frame_rotations.is_empty() {
            if let Some(f) = frames
                .iter()
                .find(|f| self.frame_rotation(f.sequence, f.frame).is_none())
            {
                return Err(format!(
                    "frame_rotations has no entry for sequence {} frame {}",
                    f.sequence, f.frame
                ));
            }
        }
        let mut seen = std::collections::HashSet::new();
        for p in &self.phases {
            if p.phase >= meta.frames_per_cycle {
                return Err(format!(
                    "phase {} of cycle {}: a cycle has {} phases",
                    p.phase, p.cycle, meta.frames_per_cycle
                ));
            }
            if !seen.insert((p.cycle, p.phase)) {
                return Err(format!("cycle {} phase {} appears twice", p.cycle, p.phase));
            }
            if p.rotation_vector.iter().any(|v| !v.is_finite()) {
                return Err(format!(
                    "cycle {} phase {}: rotation_vector is not finite",
                    p.cycle, p.phase
                ));
            }
        }
        if self.lag_s.is_some_and(|l| !l.is_finite()) {
            return Err("lag_s is not finite".into());
        }
        Ok(())
    }
}

/// A dataset ready for the engine: frames sorted by (sequence, frame), poses per sequence
/// sorted by time.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The folder it was read from (`None` for in-memory data).
    pub root: Option<PathBuf>,
    pub meta: DatasetMeta,
    pub frames: Vec<FrameEntry>,
    /// `[sequence 1, sequence 2]`.
    pub poses: [Vec<PoseSample>; 2],
    pub truth: Option<Truth>,
    /// Non-fatal findings while reading (e.g. quaternion norms slightly off).
    pub warnings: Vec<String>,
    /// Frames left out because the tracker does not cover their tracker time (warned about).
    pub frames_left_out: usize,
}

impl Dataset {
    /// The probe pose at time `t` for a sequence: slerp + lerp between the two tracker
    /// samples around `t`, which must be at most `max_pose_gap_s` apart. A sample at
    /// exactly `t` is used as is.
    pub fn pose_at(&self, sequence: u8, t: f64) -> Result<Pose, String> {
        let samples = &self.poses[(sequence as usize).saturating_sub(1).min(1)];
        pose_at(samples, t, self.meta.max_pose_gap_s)
    }

    /// A frame's pose: at its tracker time (`t − tracker_lag_s`, [`DatasetMeta::tracker_time`]).
    pub fn frame_pose(&self, f: &FrameEntry) -> Result<Pose, String> {
        self.pose_at(f.sequence, self.meta.tracker_time(f.timestamp_s))
    }
}

/// The largest timestamp (in magnitude) a recording may hold, s (317 years): beyond it
/// the nanosecond grid overflows (`1e308 s` became infinite) and a live message's
/// integer nanoseconds could not carry it.
pub const MAX_TIMESTAMP_S: f64 = 1e10;

/// A time in seconds on the nanosecond grid: `round(t·10⁹) / 10⁹`. Every timestamp the
/// engine uses — read from a dataset folder, simulated, or received live as integer
/// nanoseconds (`ns as f64 / 1e9`) — is on this grid, so the same instant is the same
/// f64 whichever way it came (and the grid is idempotent).
pub fn whole_ns(t: f64) -> f64 {
    (t * 1e9).round() / 1e9
}

/// A time in a message: to the microsecond, in exponent form when absurdly large.
fn time(t: f64) -> String {
    if t.abs() < 1e12 {
        format!("{t:.6}")
    } else {
        crate::error::shown_number(t)
    }
}

/// See [`Dataset::pose_at`]. `samples` must be sorted by time.
pub fn pose_at(samples: &[PoseSample], t: f64, max_gap: f64) -> Result<Pose, String> {
    if samples.is_empty() {
        return Err("no tracker samples for this sequence".into());
    }
    let i = samples.partition_point(|s| s.timestamp_s < t);
    if i < samples.len() && samples[i].timestamp_s == t {
        return Ok(samples[i].pose);
    }
    if i == 0 || i == samples.len() {
        let nearest = if i == 0 {
            samples[0].timestamp_s
        } else {
            samples[samples.len() - 1].timestamp_s
        };
        return Err(format!(
            "no tracker pose within reach at t = {} s (tracker samples span {}..{} s, nearest {} s)",
            time(t),
            time(samples[0].timestamp_s),
            time(samples[samples.len() - 1].timestamp_s),
            time(nearest)
        ));
    }
    let (a, b) = (&samples[i - 1], &samples[i]);
    let gap = b.timestamp_s - a.timestamp_s;
    if gap > max_gap {
        return Err(format!(
            "no tracker pose within reach at t = {} s: the samples around it ({} s, {} s) are {} s apart, more than {max_gap} s",
            time(t),
            time(a.timestamp_s),
            time(b.timestamp_s),
            crate::error::shown_number(gap)
        ));
    }
    let s = (t - a.timestamp_s) / gap;
    Ok(a.pose.interpolate(&b.pose, s))
}
