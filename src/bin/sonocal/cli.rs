//! The command line's grammar (clap): every command, its arguments and their help. What
//! each does is in the modules named after it; `main` dispatches.

use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};

use sonocal::calibrate::estimate::EstimateMode;
use sonocal::detect::orb;

use super::values;

#[derive(Parser)]
#[command(
    name = "sonocal",
    version,
    about = "Dynamic ultrasound calibration for a breast intervention robot (Guo et al. 2022)"
)]
pub(crate) struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Replace outputs that are already there: files, and folders holding only what
    /// sonocal writes in them. Without it an existing output is refused before any work.
    #[arg(long, global = true)]
    pub force: bool,
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum FidelityArg {
    Ideal,
    Realistic,
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum BackendArg {
    Cpu,
    Gpu,
    Auto,
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum DetectorArg {
    Markers,
    Orb,
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum FitnessArg {
    Paper,
    Full,
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum RotationArg {
    Paper,
    Unit,
}

#[derive(Subcommand)]
pub(crate) enum Command {
    /// Simulate the built-in phantom, calibrate it, print the paper's Tables 3–4 with
    /// this engine's measured rows, write the result JSON and the θ(t) figure.
    Demo {
        /// Folder for result.json and theta.png (created if missing).
        #[arg(long, default_value = "sonocal-demo")]
        out: PathBuf,
        /// Seed of every random draw (simulation and swarm).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Breathing cycles to simulate (at least 2: the cross-cycle protocol needs two).
        #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(2..=1000))]
        cycles: u32,
        /// Keep the simulated dataset folder in OUT/dataset instead of a temporary folder.
        #[arg(long)]
        keep_data: bool,
        /// Where detection and the swarm run: `auto` (a hardware GPU if any, else the CPU), `gpu`, `cpu`.
        #[arg(long, value_enum, default_value = "auto")]
        backend: BackendArg,
        /// The live stack instead: start the frame and tracker acquisition processes and
        /// the engine over iceoryx2, run the cycles in real time, stop them all, print the
        /// tables from what the engine published.
        #[arg(long)]
        live: bool,
    },
    /// Write a simulated dataset folder (docs/formats.md) with its ground truth.
    Simulate {
        /// The dataset folder to write (must not exist, or be empty).
        out: PathBuf,
        /// `realistic` (tracker noise, its own clock, drift) or `ideal` (none of these).
        #[arg(long, value_enum, default_value = "realistic")]
        fidelity: FidelityArg,
        /// Breathing cycles per sequence.
        #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=1000))]
        cycles: u32,
        /// Seed of every random draw (speckle, tracker noise, breath, a random rig).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Write each curve as PLUS records it — a video and a tracker sequence file, named
        /// in dataset.json's `recordings` — instead of frames.csv, poses.csv and PNGs.
        #[arg(long)]
        as_plus: bool,
        #[command(flatten)]
        rig: RigArgs,
    },
    /// Calibrate a dataset folder and report CR/TRE (and errors against truth if present).
    Calibrate {
        /// A dataset folder (docs/formats.md), or a sequence file (.mha / .igs.mha / .mhd).
        dataset: PathBuf,
        /// For a sequence file without sonocal's geometry (a PLUS recording): the
        /// dataset.json giving the markers and bracket.
        #[arg(long)]
        meta: Option<PathBuf>,
        /// Write the result (docs/formats.md) here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write the θ(t) figure here (PNG).
        #[arg(long)]
        figure: Option<PathBuf>,
        /// Write each phase's image → breast transform per curve into this folder as ITK
        /// transform files (3D Slicer reads them), and PNG figures: per-marker errors, the
        /// detections drawn on a frame.
        #[arg(long)]
        export: Option<PathBuf>,
        /// Where detection and the swarm run: `auto` (a hardware GPU if any, else the CPU), `gpu`, `cpu`.
        #[arg(long, value_enum, default_value = "auto")]
        backend: BackendArg,
        #[command(flatten)]
        method: MethodArgs,
        /// Skip the Levenberg–Marquardt refinement after the swarm.
        #[arg(long)]
        no_refine: bool,
    },
    /// OpenCV-compatible ORB on one 8-bit grey image.
    Orb {
        /// An 8-bit grey image (PNG, TIFF, BMP or JPEG; grey stored as RGB is read as grey).
        image: PathBuf,
        /// Features to keep (OpenCV's `nfeatures`).
        #[arg(long, default_value_t = orb::DEFAULT_NFEATURES, value_parser = values::count)]
        nfeatures: usize,
        /// Write the keypoints and descriptors here (JSON).
        #[arg(long)]
        json: PathBuf,
        /// `gpu` runs every ORB kernel on the GPU (same output as the CPU).
        #[arg(long, value_enum, default_value = "cpu")]
        backend: BackendArg,
    },
    /// CPU against GPU on the same fixture (one simulated cycle in memory): markers,
    /// swarm, the whole recalibration, ORB and an empty submission, then one calibration
    /// stage by stage with the machine's floor under the markers; a table and JSON.
    Bench {
        /// Also write the table here (JSON).
        #[arg(long)]
        json: Option<PathBuf>,
        /// `auto` (default) adds the GPU when any adapter exists, a software one included
        /// (the table says so); `gpu` requires one; `cpu` times the CPU only.
        #[arg(long, value_enum, default_value = "auto")]
        backend: BackendArg,
        /// Timed runs per stage after a warm-up (the median is reported).
        #[arg(long, default_value_t = 5, value_parser = values::count)]
        repeat: usize,
        /// Frames the ORB rows run on (of the cycle's 180).
        #[arg(long, default_value_t = 180, value_parser = values::count)]
        orb_frames: usize,
        /// Seed of the simulated cycle.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Publish a dataset folder (or a freshly simulated phantom) on the live services, at
    /// its timestamps or as fast as possible: the frames (`--frames`) or the tracker
    /// samples (`--poses`), each as its own process as a real stack has them (both flags,
    /// or neither: both, from two threads).
    Acquire {
        /// A dataset folder (docs/formats.md) or a sequence file written by `sonocal convert` (omit with --simulate).
        dataset: Option<PathBuf>,
        /// Publish a freshly simulated phantom (the default rig) instead of a dataset.
        #[arg(long)]
        simulate: bool,
        /// Breathing cycles of the simulated phantom.
        #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=1000))]
        cycles: u32,
        /// Seed of the simulated phantom.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Publish the frames (alone: this process is the frame grabber).
        #[arg(long)]
        frames: bool,
        /// Publish the tracker samples (alone: this process is the tracker).
        #[arg(long)]
        poses: bool,
        /// `real` (the dataset's clock), `max`, or a speed-up factor such as `4`
        /// (0.001 to 10⁶).
        #[arg(long, default_value = "real", value_parser = values::rate)]
        rate: sonocal::live::stream::Rate,
        /// Play the dataset this many times back to back, frame indices and timestamps
        /// continuing (a long run, e.g. the soak, from a short recording); its frames are
        /// decoded once when their pixels fit in 256 MiB.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
        repeat: u32,
        /// Service name prefix (several stacks can run side by side).
        #[arg(long, default_value = "sonocal")]
        service: String,
        /// End when the process PID (this one's parent, `demo --live`) is gone.
        #[arg(long, hide = true, value_name = "PID")]
        exit_with_parent: Option<u32>,
    },
    /// The live engine: subscribe to frames and poses, recalibrate each phase as soon as
    /// both sequences have its frame, publish each phase and each cycle's CR/TRE.
    Serve {
        /// The stack's dataset.json (image geometry, markers, bracket), or its folder.
        meta: PathBuf,
        /// Service name prefix the acquisition publishes under.
        #[arg(long, default_value = "sonocal")]
        service: String,
        /// Stop after this many completed cycles (default: run until SIGINT/SIGTERM).
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        cycles: Option<u64>,
        /// Stop after this many seconds without input, once input has arrived.
        #[arg(long, value_parser = values::seconds)]
        idle_exit: Option<f64>,
        #[command(flatten)]
        method: MethodArgs,
        /// At the end, write every phase recalibrated as a result (docs/formats.md).
        #[arg(long)]
        json: Option<PathBuf>,
        /// Where each frame is detected and each phase's swarm runs: `auto` (default)
        /// takes a hardware GPU when there is one, `gpu` any adapter (lavapipe included).
        #[arg(long, value_enum, default_value = "auto")]
        backend: BackendArg,
        /// Also serve the results over OpenIGTLink (3D Slicer): `PORT` (127.0.0.1) or
        /// `HOST:PORT`; port 0 picks a free one, printed on stderr (docs/igtl.md).
        #[arg(long, value_name = "[HOST:]PORT", value_parser = values::listen_addr)]
        igtl_listen: Option<String>,
    },
    /// Bright dots (wire cross-sections, balls) in every frame of a PLUS / MetaImage
    /// sequence file or a dataset folder, sub-pixel; with --config the N-wire patterns.
    Detect {
        /// A .mha / .igs.mha / .mhd sequence file or a dataset folder (docs/formats.md).
        input: PathBuf,
        /// Write every frame's dots (and with --config their wires) here (JSON).
        #[arg(long)]
        json: PathBuf,
        /// A PLUS device-set configuration: its segmentation settings and N-wire phantom
        /// (each frame's dots identified by wire).
        #[arg(long)]
        config: Option<PathBuf>,
        /// A PLUS freehand-calibration results file: compare with its segmented points.
        #[arg(long)]
        reference: Option<PathBuf>,
    },
    /// N-wire phantom calibration (PLUS fCal's method): image → probe and PRE3D.
    Nwire {
        /// The PLUS device-set configuration (phantom wires, Phantom → Reference).
        #[arg(long)]
        config: PathBuf,
        /// The calibration recording (sequence file).
        #[arg(long)]
        calibration: PathBuf,
        /// The validation recording (sequence file).
        #[arg(long)]
        validation: PathBuf,
        /// Write the calibration and PRE3D here (JSON).
        #[arg(long)]
        json: PathBuf,
        /// PLUS's results file for the same recordings: report how far apart they are.
        #[arg(long)]
        baseline: Option<PathBuf>,
        /// Write image → probe as an ITK transform file (3D Slicer reads it).
        #[arg(long)]
        itk: Option<PathBuf>,
    },
    /// The paper's Table 4 with measured rows: this engine's dynamic method on the
    /// simulated phantom (CR/TRE, both protocols) and N-wire calibration on the real PLUS
    /// recordings (PRE3D), next to the paper's quoted figures.
    Compare {
        /// Folder with the PLUS recordings, configuration and results (default: the
        /// copy in this source tree's tests/data/plus).
        #[arg(long)]
        plus: Option<PathBuf>,
        /// Seed of the simulated phantom for the dynamic method's rows.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Also write the table here (JSON).
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Convert between a sequence file (.mha / .igs.mha / .mhd) and a dataset (docs/formats.md)
    /// folder, either way.
    Convert {
        /// A sequence file or a dataset folder.
        input: PathBuf,
        /// The sequence file (.mha / .igs.mha / .mhd) or dataset folder to write.
        output: PathBuf,
        /// Reading a PLUS recording: the dataset.json with the markers and bracket.
        #[arg(long)]
        meta: Option<PathBuf>,
        /// Writing a sequence file: store the pixels uncompressed.
        #[arg(long)]
        uncompressed: bool,
    },
    /// Temporal calibration, as PLUS fCal's: how late the frames' timestamps are against
    /// the tracker's (dataset.json's `tracker_lag_s`), from a recording of a flat
    /// reflector (a water tank's bottom) with the probe moved up and down (docs/temporal.md).
    Temporal {
        /// The video: a sequence file (.mha / .igs.mha / .mhd). Without --tracker, its
        /// frames' own transforms are the tracker's.
        video: PathBuf,
        /// The tracker's own sequence file (PLUS's separate tracker buffer).
        #[arg(long)]
        tracker: Option<PathBuf>,
        /// The probe's transform: carried, inverted or composed (`ProbeToReference` from
        /// `ProbeToTracker` and `ReferenceToTracker`). Default `ProbeToReference` where the
        /// frames can make it, else `ProbeToTracker`.
        #[arg(long)]
        probe_transform: Option<String>,
        /// Search the lag within ±this: seconds, or with `ms` (up to 5 s).
        #[arg(long, value_parser = values::max_lag_s, default_value = "0.5")]
        max_lag: f64,
        /// The part of each frame searched for the line, `X,Y,WIDTH,HEIGHT` in pixels
        /// (PLUS's ClipRectangleOrigin and ClipRectangleSize). Default: the whole frame.
        #[arg(long, value_parser = values::clip)]
        clip: Option<sonocal::temporal::Clip>,
        /// Write the result here (JSON, docs/temporal.md).
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write both signals before and after alignment here (PNG).
        #[arg(long)]
        figure: Option<PathBuf>,
    },
    /// Print the engine's results live: phase, θ, fitness, latency, dropped and rejected.
    Watch {
        /// Service name prefix the engine publishes under.
        #[arg(long, default_value = "sonocal")]
        service: String,
        /// Stop after this many phases (default: until SIGINT/SIGTERM).
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        phases: Option<u64>,
    },
    /// Serve a dataset or sequence file over OpenIGTLink as PlusServer serves a tracked
    /// probe: each frame an IMAGE, each tracker sample a TRANSFORM, at the dataset's
    /// timestamps, to the first client that connects (docs/igtl.md).
    IgtlReplay {
        /// A dataset folder or a sequence file (.mha / .igs.mha / .mhd).
        input: PathBuf,
        /// For a PLUS recording: the dataset.json with the geometry.
        #[arg(long)]
        meta: Option<PathBuf>,
        /// `PORT` (this machine only: 127.0.0.1) or `HOST:PORT` (0.0.0.0:PORT for others);
        /// port 0 picks a free one, printed on stderr.
        #[arg(long, default_value = "18944", value_parser = values::listen_addr)]
        listen: String,
        /// `real` (the dataset's clock), `max`, or a speed-up factor such as `4`.
        #[arg(long, default_value = "real", value_parser = values::rate)]
        rate: sonocal::live::stream::Rate,
        /// The IMAGE messages' device name.
        #[arg(long, default_value = "Image_Reference", value_parser = values::device_name)]
        image_device: String,
        /// The TRANSFORM messages' device name.
        #[arg(long, default_value = "ProbeToTracker", value_parser = values::device_name)]
        probe_device: String,
        /// OpenIGTLink header version: 2 (protocol 3, with `SonocalSequence` and
        /// `SonocalFrame` metadata) or 1 (protocol 1–2, no metadata).
        #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u16).range(1..=2))]
        header_version: u16,
    },
    /// Acquire from an OpenIGTLink server (PlusServer): the IMAGE messages of one device
    /// as frames, the TRANSFORM messages of the probe as tracker samples, published to the
    /// live stack; reconnects when the server goes away (docs/igtl.md).
    IgtlAcquire {
        /// The stack's dataset.json (the frames' size and spacing are checked against it),
        /// or its folder.
        meta: PathBuf,
        /// The server, `HOST:PORT`.
        #[arg(long, value_name = "HOST:PORT", value_parser = values::connect_addr)]
        connect: String,
        /// Service name prefix to publish under.
        #[arg(long, default_value = "sonocal")]
        service: String,
        /// The IMAGE device whose images are the frames.
        #[arg(long, default_value = "Image_Reference", value_parser = values::device_name)]
        image_device: String,
        /// The TRANSFORM device that is the probe's pose in the tracker.
        #[arg(long, default_value = "ProbeToTracker", value_parser = values::device_name)]
        probe_device: String,
        /// The curve (1 or 2) of messages without `SonocalSequence` metadata.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=2))]
        sequence: u32,
        /// Take the frames' spacing from dataset.json whatever the IMAGE says (a server
        /// sending its images in pixels, 1 mm each).
        #[arg(long)]
        trust_dataset_spacing: bool,
        /// Seconds of silence after which a connection is given up and made again.
        #[arg(long, default_value = "5", value_parser = values::seconds)]
        silence: f64,
        /// Stop with an error after this many seconds without a connection (default: try
        /// until SIGINT/SIGTERM).
        #[arg(long, value_parser = values::seconds)]
        give_up: Option<f64>,
    },
    /// The paper's printed worked example under both readings of α.
    Paper {
        /// Seed of the swarm.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

/// The calibration method's choices, shared by `calibrate` and `serve`.
#[derive(clap::Args, Clone, Copy)]
pub(crate) struct MethodArgs {
    /// `markers` (the bright-sphere detector, default) or `orb` (the paper's ORB extraction).
    #[arg(long, value_enum, default_value = "markers")]
    pub detector: DetectorArg,
    /// `full` (all three coordinates of every marker, default) or `paper` (eq. 12's zero coordinates).
    #[arg(long, value_enum, default_value = "full")]
    pub fitness: FitnessArg,
    /// `unit` (a rotation vector, default) or `paper` (θ and an unnormalised axis, as printed).
    #[arg(long, value_enum, default_value = "unit")]
    pub rotation: RotationArg,
    /// Seed of the swarm's random numbers.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Shared parameters to estimate from the recording: auto (what the data identify),
    /// none, offset (the axial echo-to-centre offset), lag (tracker–image), offset,lag.
    #[arg(long, default_value = "auto", value_parser = parse_estimate)]
    pub estimate: EstimateMode,
}

pub(crate) fn parse_estimate(s: &str) -> Result<EstimateMode, String> {
    EstimateMode::parse(s)
}

/// `simulate`'s rig options.
#[derive(clap::Args, Default)]
pub(crate) struct RigArgs {
    /// A preset rig: default, saturated, fine, physical, high-frequency, lag, still,
    /// big-ball, real-rig, or random (a member of the family drawn from the seed). The
    /// options below change it further. `water-tank` writes a temporal calibration's
    /// recording instead (a video and a tracker file, for `sonocal temporal`).
    #[arg(long, default_value = "default")]
    pub scenario: String,
    /// The balls' echo: `classic`, or `pulse` and/or key=value pairs, e.g.
    /// `pulse,mhz=4,gain=45,speckle=0.2,tail=none,background=0.5,tgc=1`
    /// (docs/simulator.md lists the keys).
    #[arg(long)]
    pub echo: Option<String>,
    /// How late the frames' timestamps are against the tracker: seconds, or with `ms`
    /// (within ±1 s).
    #[arg(long, value_parser = values::lag_s, allow_hyphen_values = true)]
    pub lag: Option<f64>,
    /// The balls' radius, mm (written to dataset.json as ball_radius_mm; above 0, at most 10).
    #[arg(long, value_parser = values::radius_mm)]
    pub ball_radius: Option<f64>,
    /// The radius dataset.json states, when it should differ from the true one (a rig
    /// whose balls are not what its configuration says).
    #[arg(long, value_parser = values::radius_mm)]
    pub nominal_radius: Option<f64>,
    /// The robot sweeps the probe along the curve by this much, mm (0: no sweep; at most 50).
    #[arg(long, value_parser = values::sweep_mm)]
    pub sweep: Option<f64>,
    /// The sweep's frequency, Hz (at most 50).
    #[arg(long, value_parser = values::sweep_hz)]
    pub sweep_hz: Option<f64>,
    /// Real B-mode tissue below the skin: a PLUS sequence file (.mha/.igs.mha/.mhd) whose
    /// frames are drawn in place of the simulated fat and gland (docs/simulator.md).
    #[arg(long)]
    pub tissue: Option<std::path::PathBuf>,
}

impl RigArgs {
    /// Today's phantom.
    pub fn default_rig() -> Self {
        RigArgs {
            scenario: "default".into(),
            ..RigArgs::default()
        }
    }
}
