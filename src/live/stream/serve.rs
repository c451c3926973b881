//! `sonocal serve`: the [`LiveEngine`] on what arrives, each phase and cycle published
//! as soon as it is done (docs/formats.md, the queues and the reading order).

use std::collections::HashMap;
use std::time::{Duration, Instant};

use sonocal_ipc::iceoryx2::prelude::*;
use sonocal_ipc::iceoryx2::waitset::WaitSetRunResult;
use sonocal_ipc::{self as ipc, CycleMsg, Names, PhaseMsg, MAX_MARKERS};

use crate::error::{Error, Result};
use crate::geometry::{bracket_to_breast, breast_rotation, describe_rotation};
use crate::image::GrayView;
use crate::live::order::{Order, Settled, Verdict};
use crate::live::{LiveCycle, LiveEngine, LiveOutput, LivePhase};

use super::waiting::{io2, ipc_err};

/// What `serve` counts (the `live` object of its result file).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct ServeCounts {
    pub frames: u64,
    pub poses: u64,
    /// Frames lost in the subscriber's queue (gaps in the publisher's sample numbers).
    pub dropped: u64,
    /// Tracker samples lost the same way.
    pub poses_dropped: u64,
    /// Samples refused: bad header, bad size, bad pose, order, …
    pub rejected: u64,
    /// A new publisher took over a sequence another publisher was sending (a restarted
    /// acquisition process).
    #[serde(rename = "publisher_restarts")]
    pub restarts: u64,
    /// Sample numbers that broke their publisher's count (went back, or leapt ahead and
    /// the next came before them): the sample is used, the number is not believed.
    pub bad_sample_numbers: u64,
    /// Tracker samples, frames waiting for their partner and kept phases shed by the
    /// engine's bounds (docs/formats.md, the live engine's bounds).
    pub poses_shed: u64,
    pub unpaired_shed: u64,
    pub history_shed: u64,
    /// Dead nodes whose resources were removed.
    #[serde(rename = "dead_nodes_cleaned")]
    pub dead_nodes: u64,
    pub phases: u64,
    pub cycles: u64,
    /// From the first input to the last, s.
    pub active_s: f64,
    /// Ended by SIGINT/SIGTERM (not by `--cycles` or `--idle-exit`).
    #[serde(skip)]
    pub interrupted: bool,
}

/// When `serve` stops on its own.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ServeStop {
    /// After this many completed cycles.
    pub cycles: Option<u64>,
    /// After this long without any input once something has arrived.
    pub idle: Option<Duration>,
}

/// Everything `serve` reports as it goes.
#[derive(Debug)]
pub enum ServeEvent<'a> {
    Phase(&'a LivePhase, &'a PhaseMsg),
    Cycle(&'a LiveCycle, &'a CycleMsg),
    /// A refused input: its kind (what a flood of the same is counted as) and why.
    Rejected(&'static str, String),
    DeadNodes(usize),
    /// The GPU failed; the engine continues on the CPU.
    Fallback(String),
}

/// Runs `engine` (made for the dataset's metadata, on the CPU or a GPU, keeping its
/// history or not) on the live streams until `stop` or SIGINT/SIGTERM, and returns it.
/// `ready` runs once the subscribers exist (what is published before is not kept).
pub fn serve(
    mut engine: LiveEngine,
    names: &Names,
    stop: ServeStop,
    ready: &mut dyn FnMut(),
    on_event: &mut dyn FnMut(ServeEvent<'_>),
) -> Result<(ServeCounts, LiveEngine)> {
    let node = ipc::node("sonocal-serve").map_err(ipc_err)?;
    let frames = ipc::frames_service(&node, names).map_err(ipc_err)?;
    let poses = ipc::poses_service(&node, names).map_err(ipc_err)?;
    let phases = ipc::phases_service(&node, names).map_err(ipc_err)?;
    let cycles = ipc::cycles_service(&node, names).map_err(ipc_err)?;
    let wake = ipc::engine_wake(&node, names).map_err(ipc_err)?;
    let results_wake = ipc::results_wake(&node, names).map_err(ipc_err)?;
    {
        // One engine per service name: a second would publish every phase again. (A
        // killed engine's ports were removed when this node was created.)
        use ipc::iceoryx2::service::port_factory::PortFactory as _;
        if phases.dynamic_config().number_of_publishers() > 0 {
            return Err(Error::Invalid(format!(
                "another engine already serves {:?} (its phases have a publisher): stop it, or give this one another --service",
                names.prefix
            )));
        }
    }
    let frame_sub = frames
        .subscriber_builder()
        .create()
        .map_err(io2("frames subscriber"))?;
    let pose_sub = poses
        .subscriber_builder()
        .create()
        .map_err(io2("poses subscriber"))?;
    let phase_pub = phases
        .publisher_builder()
        .create()
        .map_err(io2("phases publisher"))?;
    let cycle_pub = cycles
        .publisher_builder()
        .create()
        .map_err(io2("cycles publisher"))?;
    let listener = ipc::listener(&wake).map_err(ipc_err)?;
    let notifier = ipc::notifier(&results_wake).map_err(ipc_err)?;
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Svc>()
        .map_err(io2("waitset"))?;
    let guard = waitset
        .attach_notification(&listener)
        .map_err(io2("attaching the listener"))?;

    let fpc = engine.meta().frames_per_cycle.max(1);
    let mut counts = ServeCounts::default();
    let mut tracks = Tracks::default();
    let mut published: HashMap<(u8, u32), u64> = HashMap::new();
    let mut last_input: Option<Instant> = None;
    let mut first_input: Option<Instant> = None;
    let mut last_cleanup = Instant::now();
    let mut done = false;
    // A frame is still queued: wait for nothing before the next round.
    let mut more = false;
    ready();
    let mut ending = false;
    while !ending {
        // Stopping (asked to, or by the stop rule last round): nothing more is taken in,
        // what the engine holds is solved and published, then the loop ends.
        ending = done;
        let mut outputs: Vec<LiveOutput> = Vec::new();
        if !ending {
            'round: {
                let mut woke = false;
                let r = waitset
                    .wait_and_process_once_with_timeout(
                        |id| {
                            if id.has_event_from(&guard) {
                                woke = true;
                            }
                            CallbackProgression::Continue
                        },
                        if more {
                            Duration::ZERO
                        } else {
                            Duration::from_millis(200)
                        },
                    )
                    .map_err(io2("waiting"))?;
                // `Interrupt` is any signal iceoryx2 catches (SIGTSTP, SIGCONT, SIGUSR1, …, and
                // SIGINT/SIGTERM themselves, which the next wait then reports): only a termination
                // request ends the loop.
                if r == WaitSetRunResult::TerminationRequest {
                    counts.interrupted = true;
                    ending = true;
                    break 'round;
                }
                if woke {
                    let _ = listener.try_wait(|_| {});
                }
                // Tracker samples first, so that the frame that follows finds its pose; then one
                // frame, and back to the wait (at once when more are queued), the results of that
                // frame published first. Frames coming faster than they are detected thus never
                // starve the tracker's queue (it would overflow and later frames lose their
                // poses), a stop request is seen between any two frames, and a phase goes out as
                // soon as its frame is done.
                while let Some(s) = pose_sub.receive().map_err(io2("receiving a pose"))? {
                    let m = *s.payload();
                    counts.poses += 1;
                    last_input = Some(Instant::now());
                    let publisher = s.header().publisher_id().value();
                    tracks.note(publisher, Kind::Poses, m.sequence, m.sample, &mut counts);
                    if m.status != 0 {
                        counts.rejected += 1;
                        on_event(ServeEvent::Rejected(
                            "tracker status",
                            format!("pose sample {}: tracker status {}", m.sample, m.status),
                        ));
                        continue;
                    }
                    match engine.on_pose(
                        m.sequence,
                        m.timestamp_ns as f64 / 1e9,
                        m.quaternion,
                        m.translation,
                    ) {
                        Ok(o) => outputs.extend(o),
                        Err(e) => {
                            counts.rejected += 1;
                            on_event(ServeEvent::Rejected(e.kind(), e.to_string()));
                        }
                    }
                }
                let frame = frame_sub.receive().map_err(io2("receiving a frame"))?;
                more = frame.is_some();
                if let Some(s) = frame {
                    let h = *s.user_header();
                    counts.frames += 1;
                    last_input = Some(Instant::now());
                    let publisher = s.header().publisher_id().value();
                    tracks.note(publisher, Kind::Frames, h.sequence, h.sample, &mut counts);
                    let (w, hh) = (h.width as usize, h.height as usize);
                    // The pixels are read where they lie, in shared memory.
                    if let Some(view) = GrayView::new(w, hh, s.payload()) {
                        published.insert((h.sequence.min(255) as u8, h.frame), h.published_ns);
                        match engine.on_frame(
                            h.sequence,
                            h.frame,
                            h.timestamp_ns as f64 / 1e9,
                            view,
                        ) {
                            Ok(o) => outputs.extend(o),
                            Err(e) => {
                                counts.rejected += 1;
                                on_event(ServeEvent::Rejected(e.kind(), e.to_string()));
                            }
                        }
                    } else {
                        counts.rejected += 1;
                        on_event(ServeEvent::Rejected(
                            "frame size",
                            format!(
                                "frame sample {}: header says {w}×{hh}, payload has {} bytes",
                                h.sample,
                                s.payload().len()
                            ),
                        ));
                    }
                }
            }
        }
        // Cycle results whose shared-parameter refresh finished meanwhile.
        outputs.extend(engine.poll());
        if ending {
            outputs.extend(engine.flush());
        }
        for out in outputs {
            match out {
                LiveOutput::Phase(p) => {
                    let key = p.cycle * fpc + p.phase;
                    let sent = [1u8, 2]
                        .iter()
                        .filter_map(|&s| published.remove(&(s, key)))
                        .max()
                        .unwrap_or(0);
                    let mut msg = phase_msg(&engine, &p);
                    msg.published_ns = ipc::wall_ns();
                    msg.latency_ns = msg.published_ns.saturating_sub(sent);
                    msg.frames_dropped = counts.dropped;
                    msg.rejected = counts.rejected;
                    let _ = phase_pub.send_copy(msg);
                    let _ = notifier.notify();
                    counts.phases += 1;
                    on_event(ServeEvent::Phase(&p, &msg));
                }
                LiveOutput::Cycle(c) => {
                    let msg = cycle_msg(&c, &counts);
                    let _ = cycle_pub.send_copy(msg);
                    let _ = notifier.notify();
                    counts.cycles += 1;
                    on_event(ServeEvent::Cycle(&c, &msg));
                    if stop.cycles.is_some_and(|n| counts.cycles >= n) {
                        done = true;
                    }
                }
                LiveOutput::Rejected(r) => {
                    counts.rejected += 1;
                    on_event(ServeEvent::Rejected(r.kind(), r.to_string()));
                }
                LiveOutput::Fallback(why) => on_event(ServeEvent::Fallback(why)),
            }
        }
        // Publish times of frames whose phase never completed go after two cycles.
        if published.len() > 4 * fpc as usize {
            if let Some(&newest) = published.keys().map(|(_, f)| f).max() {
                published.retain(|&(_, f), _| f + 2 * fpc > newest);
            }
        }
        if last_cleanup.elapsed() > Duration::from_secs(1) {
            last_cleanup = Instant::now();
            let dead = ipc::cleanup_dead_nodes();
            if dead > 0 {
                counts.dead_nodes += dead as u64;
                on_event(ServeEvent::DeadNodes(dead));
            }
        }
        if first_input.is_none() {
            first_input = last_input;
        }
        if let (Some(idle), Some(last)) = (stop.idle, last_input) {
            if last.elapsed() > idle {
                done = true;
            }
        }
    }
    if let (Some(a), Some(b)) = (first_input, last_input) {
        counts.active_s = b.duration_since(a).as_secs_f64();
    }
    let e = engine.counts;
    (counts.poses_shed, counts.unpaired_shed, counts.history_shed) =
        (e.poses_shed, e.unpaired_shed, e.history_shed);
    Ok((counts, engine))
}

/// The two streams a publisher may send.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Kind {
    Frames,
    Poses,
}

/// Publishers tracked at once; the one heard from longest ago is forgotten beyond.
pub const MAX_PUBLISHERS_TRACKED: usize = 64;
/// A sample number further ahead than this is believed only once the next confirms it.
const SAMPLE_LEAP: u64 = 1 << 16;

/// One publisher's stream: its sample numbers' order.
#[derive(Debug)]
struct Track {
    order: Order<u64>,
    heard: u64,
    /// Counted as a restart already.
    took_over: bool,
}

/// Each publisher's sample numbers, kept apart (two `igtl-acquire`s, one per curve, each
/// count their own), and which publisher last sent each sequence.
#[derive(Debug, Default)]
struct Tracks {
    tracks: HashMap<(u128, Kind), Track>,
    owners: HashMap<(Kind, u32), u128>,
    tick: u64,
}

impl Tracks {
    /// Counts the samples lost before `sample` (a gap in its publisher's numbers, once it
    /// is believed) and a publisher taking over a sequence another one sent.
    fn note(
        &mut self,
        publisher: u128,
        kind: Kind,
        sequence: u32,
        sample: u64,
        counts: &mut ServeCounts,
    ) {
        self.tick += 1;
        if !self.tracks.contains_key(&(publisher, kind))
            && self.tracks.len() >= MAX_PUBLISHERS_TRACKED
        {
            if let Some(oldest) = self
                .tracks
                .iter()
                .min_by_key(|(_, t)| t.heard)
                .map(|(k, _)| *k)
            {
                self.tracks.remove(&oldest);
            }
        }
        let track = self.tracks.entry((publisher, kind)).or_insert(Track {
            order: Order::new(SAMPLE_LEAP),
            heard: 0,
            took_over: false,
        });
        track.heard = self.tick;
        if sequence <= 2 {
            let owner = self.owners.entry((kind, sequence)).or_insert(publisher);
            if *owner != publisher {
                *owner = publisher;
                if !track.took_over {
                    track.took_over = true;
                    counts.restarts += 1;
                }
            }
        }
        let lost = match kind {
            Kind::Frames => &mut counts.dropped,
            Kind::Poses => &mut counts.poses_dropped,
        };
        let mut prev = track.order.last();
        let checked = track.order.check(sample);
        match checked.settled {
            Some(Settled::Confirmed(h)) => {
                if let Some(p) = prev {
                    *lost += h - p - 1;
                }
                prev = Some(h);
            }
            Some(Settled::Wild(_)) => counts.bad_sample_numbers += 1,
            None => {}
        }
        match checked.verdict {
            Verdict::Take => {
                if let Some(p) = prev {
                    *lost += sample - p - 1;
                }
            }
            Verdict::Hold => {}
            Verdict::Back { .. } => counts.bad_sample_numbers += 1,
        }
    }
}

/// A cycle's result in its fixed message (NaN where a protocol has no test markers or a
/// shared parameter is not identified).
fn cycle_msg(c: &crate::live::LiveCycle, counts: &ServeCounts) -> CycleMsg {
    let nan = f64::NAN;
    let lopo = c.leave_one_phase_out;
    let cross = c.cross_cycle;
    let mut m = CycleMsg {
        cycle: c.cycle,
        solved: c.solved as u32,
        lopo_cr_mm: lopo.map_or(nan, |v| v.cr_mm),
        lopo_tre_mm: lopo.map_or(nan, |v| v.tre_mm),
        cross_cr_mm: cross.map_or(nan, |v| v.cr_mm),
        cross_tre_mm: cross.map_or(nan, |v| v.tre_mm),
        frames: counts.frames,
        frames_dropped: counts.dropped,
        rejected: counts.rejected,
        estimated: 0,
        identified: 0,
        offset_mm: nan,
        offset_ci95_mm: [nan; 2],
        lag_s: nan,
        lag_ci95_s: [nan; 2],
        applied: 0,
        reserved: 0,
    };
    if let Some(e) = &c.estimated {
        for (bit, p) in [(1u32, &e.offset_mm), (2, &e.lag_s)] {
            if p.estimated {
                m.estimated |= bit;
            }
            if p.is_applied() {
                m.applied |= bit;
            }
            if let (Some(v), Some(ci)) = (p.value, p.ci95) {
                m.identified |= bit;
                if bit == 1 {
                    m.offset_mm = v;
                    m.offset_ci95_mm = ci;
                } else {
                    m.lag_s = v;
                    m.lag_ci95_s = ci;
                }
            }
        }
    }
    m
}

/// A phase as a result gives it, in a fixed message.
fn phase_msg(engine: &LiveEngine, p: &LivePhase) -> PhaseMsg {
    let meta = engine.meta();
    let mut m = PhaseMsg {
        cycle: p.cycle,
        phase: p.phase,
        ..PhaseMsg::default()
    };
    for (s, f) in p.frames.iter().enumerate() {
        let Some(f) = f else { continue };
        m.marker_count[s] = f.markers.len().min(MAX_MARKERS) as u32;
        for (i, mk) in f.markers.iter().take(MAX_MARKERS).enumerate() {
            if let Some(px) = mk {
                m.markers_px[s][i] = *px;
                m.found_mask[s] |= 1 << i;
            }
        }
    }
    let Some(sol) = &p.solution else { return m };
    let mode = engine.config().rotation;
    let (theta, axis, rv) = describe_rotation(mode, &sol.params);
    m.solved = 1;
    m.stop = match sol.stop {
        crate::solve::pso::StopRule::Target => 1,
        crate::solve::pso::StopRule::Stagnation => 2,
        crate::solve::pso::StopRule::MaxIter => 3,
    };
    m.iterations = sol.iterations;
    m.theta_rad = theta;
    m.axis = axis;
    m.rotation_vector = rv;
    m.fitness = sol.fitness;
    let r = breast_rotation(mode, &sol.params);
    let t = bracket_to_breast(&r, meta.bracket_to_breast_translation_mm);
    for (s, f) in p.frames.iter().enumerate() {
        if let Some(f) = f {
            let itb = t * f.image_to_bracket;
            for row in 0..4 {
                for col in 0..4 {
                    m.image_to_breast[s][row * 4 + col] = itb[(row, col)];
                }
            }
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    fn counts_of(samples: &[(u128, Kind, u32, u64)]) -> ServeCounts {
        let mut t = Tracks::default();
        let mut c = ServeCounts::default();
        for &(p, k, s, n) in samples {
            t.note(p, k, s, n, &mut c);
        }
        c
    }

    #[test]
    fn two_publishers_count_their_own_samples() {
        // Curve 1's publisher and curve 2's, interleaved, each numbering from 0.
        let mut v = Vec::new();
        for n in 0..100u64 {
            v.push((1, Kind::Frames, 1, n));
            if n >= 30 {
                v.push((2, Kind::Frames, 2, n - 30));
            }
        }
        let c = counts_of(&v);
        assert_eq!((c.dropped, c.restarts, c.bad_sample_numbers), (0, 0, 0));
    }

    #[test]
    fn a_lying_number_is_not_believed_and_a_real_gap_is_counted() {
        let v: Vec<_> = [0, 1, 2, u64::MAX - 1, 3, 4, 10, 11]
            .iter()
            .map(|&n| (7, Kind::Poses, 1, n))
            .collect();
        let c = counts_of(&v);
        assert_eq!((c.poses_dropped, c.bad_sample_numbers), (5, 1));
    }

    #[test]
    fn a_new_publisher_of_a_sequence_is_a_restart() {
        let mut v: Vec<_> = (0..10).map(|n| (1, Kind::Frames, 1, n)).collect();
        v.extend((0..10).map(|n| (2, Kind::Frames, 1, n)));
        let c = counts_of(&v);
        assert_eq!((c.restarts, c.dropped, c.bad_sample_numbers), (1, 0, 0));
    }
}
