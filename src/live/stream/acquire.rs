//! `sonocal acquire`: one stream of a dataset (its frames or its tracker samples)
//! published on its own clock, never blocking on a slow subscriber.

use std::time::{Duration, Instant};

use sonocal_ipc::{self as ipc, FrameHeader, Names, PoseMsg};

use crate::error::Result;
use crate::io::dataset::load_frame;
use crate::recording::Dataset;

use super::waiting::{io2, ipc_err, wait_or_stop, LINGER};

/// How fast `acquire` publishes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rate {
    /// At the dataset's timestamps, `speed` times real time (1.0: real time).
    Real(f64),
    /// As fast as it can.
    Max,
}

/// Which stream an acquisition process publishes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    Frames,
    Poses,
}

/// What an acquisition process did.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct AcquireReport {
    pub sent: u64,
    pub seconds: f64,
    /// Stopped by SIGINT/SIGTERM before the end.
    pub interrupted: bool,
}

/// The most pixels a replay keeps decoded between its passes (bytes).
pub const REPLAY_CACHE_BYTES: usize = 256 << 20;

/// Publishes one stream of a dataset in time order; never blocks on a slow subscriber.
/// `repeat` plays the dataset that many times back to back, frame indices and timestamps
/// continuing (a long run from a short recording: the soak).
pub fn acquire(
    ds: &Dataset,
    names: &Names,
    stream: Stream,
    rate: Rate,
    repeat: u32,
) -> Result<AcquireReport> {
    let role = match stream {
        Stream::Frames => "sonocal-acquire-frames",
        Stream::Poses => "sonocal-acquire-poses",
    };
    let node = ipc::node(role).map_err(ipc_err)?;
    let wake = ipc::engine_wake(&node, names).map_err(ipc_err)?;
    let notifier = ipc::notifier(&wake).map_err(ipc_err)?;
    // (time, what): frames of both sequences, or samples of both, interleaved by time.
    let mut items: Vec<(f64, usize, usize)> = match stream {
        Stream::Frames => ds
            .frames
            .iter()
            .enumerate()
            .map(|(i, f)| (f.timestamp_s, 0, i))
            .collect(),
        Stream::Poses => (0..2)
            .flat_map(|s| (0..ds.poses[s].len()).map(move |i| (s, i)))
            .map(|(s, i)| (ds.poses[s][i].timestamp_s, s, i))
            .collect(),
    };
    items.sort_by(|a, b| a.0.total_cmp(&b.0));
    let bytes = ds.meta.image.width as usize * ds.meta.image.height as usize;
    let (frame_pub, pose_pub) = match stream {
        Stream::Frames => {
            let service = ipc::frames_service(&node, names).map_err(ipc_err)?;
            (
                Some(ipc::frame_publisher(&service, bytes).map_err(ipc_err)?),
                None,
            )
        }
        Stream::Poses => {
            let service = ipc::poses_service(&node, names).map_err(ipc_err)?;
            (None, Some(ipc::pose_publisher(&service).map_err(ipc_err)?))
        }
    };
    let start = Instant::now();
    // Both acquisition processes anchor on the dataset's first instant (frames or
    // tracker), so that a frame and the tracker samples around it go out together, as
    // they would from one clock.
    let t0 = ds
        .frames
        .iter()
        .map(|f| f.timestamp_s)
        .chain(ds.poses.iter().flatten().map(|p| p.timestamp_s))
        .fold(f64::INFINITY, f64::min);
    let t0 = if t0.is_finite() { t0 } else { 0.0 };
    let mut report = AcquireReport::default();
    // One pass lasts from the dataset's first instant to one frame period after its last
    // (frames or tracker: both processes shift each pass by the same amount).
    let last = ds
        .frames
        .iter()
        .map(|f| f.timestamp_s)
        .chain(ds.poses.iter().flatten().map(|p| p.timestamp_s))
        .fold(t0, f64::max);
    let span = last - t0 + 1.0 / ds.meta.fps.max(1e-3);
    let frames_per_pass = ds.frames.iter().map(|f| f.frame + 1).max().unwrap_or(0);
    let n = items.len();
    // A recording played more than once is decoded once, when its pixels fit in
    // [`REPLAY_CACHE_BYTES`]: a replay as fast as possible then runs at the transport's
    // speed, not the image decoder's.
    let cache_frames = repeat > 1
        && stream == Stream::Frames
        && ds.frames.len().saturating_mul(bytes) <= REPLAY_CACHE_BYTES;
    let mut decoded: Vec<Option<std::sync::Arc<crate::image::GrayImage>>> =
        vec![None; if cache_frames { ds.frames.len() } else { 0 }];
    for k in 0..n * repeat.max(1) as usize {
        let pass = (k / n.max(1)) as u32;
        let (t, s, i) = items[k % n];
        let t = crate::recording::whole_ns(t + pass as f64 * span);
        if let Rate::Real(speed) = rate {
            let due = Duration::from_secs_f64(((t - t0) / speed.max(1e-6)).max(0.0));
            let now = start.elapsed();
            if due > now && !wait_or_stop(&node, due - now) {
                report.interrupted = true;
                break;
            }
        } else if !wait_or_stop(&node, Duration::ZERO) {
            report.interrupted = true;
            break;
        }
        if let Some(p) = &frame_pub {
            let f = &ds.frames[i];
            let img = match decoded.get_mut(i) {
                Some(Some(img)) => img.clone(),
                Some(slot) => slot.insert(load_frame(ds, f)?).clone(),
                None => load_frame(ds, f)?,
            };
            let mut sample = p
                .loan_slice_uninit(img.data.len())
                .map_err(io2("loaning a frame"))?;
            *sample.user_header_mut() = FrameHeader {
                sequence: f.sequence as u32,
                frame: f.frame + pass * frames_per_pass,
                width: img.width as u32,
                height: img.height as u32,
                timestamp_ns: (t * 1e9).round() as u64,
                sample: k as u64,
                published_ns: ipc::wall_ns(),
            };
            let sample = sample.write_from_slice(&img.data);
            sample.send().map_err(io2("sending a frame"))?;
        }
        if let Some(p) = &pose_pub {
            let ps = &ds.poses[s][i];
            let tr = ps.pose.translation;
            let msg = PoseMsg {
                sequence: s as u32 + 1,
                status: 0,
                timestamp_ns: (t * 1e9).round() as u64,
                sample: k as u64,
                published_ns: ipc::wall_ns(),
                quaternion: ps.ndi_quaternion,
                translation: [tr.x, tr.y, tr.z],
            };
            p.send_copy(msg).map_err(io2("sending a pose"))?;
        }
        let _ = notifier.notify();
        report.sent += 1;
    }
    report.seconds = start.elapsed().as_secs_f64();
    // A sample lives in its publisher's memory until received: stay a moment so that the
    // subscribers take the last ones before this process's ports go.
    if !report.interrupted {
        let _ = wait_or_stop(&node, LINGER);
    }
    Ok(report)
}
