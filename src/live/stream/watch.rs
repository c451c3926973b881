//! `sonocal watch`: prints what the engine publishes.

use std::time::Duration;

use sonocal_ipc::iceoryx2::prelude::*;
use sonocal_ipc::iceoryx2::waitset::WaitSetRunResult;
use sonocal_ipc::{self as ipc, Names};

use crate::error::Result;

use super::waiting::{io2, ipc_err};

/// Prints what the engine publishes until SIGINT/SIGTERM or `limit` phases.
pub fn watch(names: &Names, limit: Option<u64>, print: &mut dyn FnMut(&str)) -> Result<u64> {
    let node = ipc::node("sonocal-watch").map_err(ipc_err)?;
    let phases = ipc::phases_service(&node, names).map_err(ipc_err)?;
    let cycles = ipc::cycles_service(&node, names).map_err(ipc_err)?;
    let wake = ipc::results_wake(&node, names).map_err(ipc_err)?;
    let phase_sub = phases
        .subscriber_builder()
        .create()
        .map_err(io2("phases subscriber"))?;
    let cycle_sub = cycles
        .subscriber_builder()
        .create()
        .map_err(io2("cycles subscriber"))?;
    let listener = ipc::listener(&wake).map_err(ipc_err)?;
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Svc>()
        .map_err(io2("waitset"))?;
    let _guard = waitset
        .attach_notification(&listener)
        .map_err(io2("attaching the listener"))?;
    print("cycle phase     θ (°)      fitness  stop        latency (ms)  dropped  rejected");
    let mut seen = 0u64;
    loop {
        let r = waitset
            .wait_and_process_once_with_timeout(
                |_| CallbackProgression::Continue,
                Duration::from_millis(500),
            )
            .map_err(io2("waiting"))?;
        if r == WaitSetRunResult::TerminationRequest {
            break;
        }
        let _ = listener.try_wait(|_| {});
        while let Some(s) = phase_sub.receive().map_err(io2("receiving a phase"))? {
            let m = *s.payload();
            print(&format!(
                "{:>5} {:>5} {:>9.4} {:>12.4e}  {:<10} {:>13.2} {:>8} {:>9}",
                m.cycle,
                m.phase,
                m.theta_rad.to_degrees(),
                m.fitness,
                ipc::STOP_NAMES.get(m.stop as usize).copied().unwrap_or("?"),
                m.latency_ns as f64 * 1e-6,
                m.frames_dropped,
                m.rejected
            ));
            seen += 1;
        }
        while let Some(s) = cycle_sub.receive().map_err(io2("receiving a cycle"))? {
            let c = *s.payload();
            let shared = |bit: u32, v: f64, unit: &str, scale: f64| {
                if c.applied & bit != 0 {
                    format!("{:+.3} {unit}", v * scale)
                } else if c.identified & bit != 0 {
                    format!(
                        "{:+.3} {unit} (consistent with none: not applied)",
                        v * scale
                    )
                } else if c.estimated & bit != 0 {
                    "not identified".to_string()
                } else {
                    "not estimated".to_string()
                }
            };
            print(&format!(
                "cycle {} done: {} phases solved; LOPO CR {:.3} TRE {:.3} mm; cross-cycle CR {:.3} TRE {:.3} mm; offset {}, lag {}; {} frames, {} dropped, {} rejected",
                c.cycle, c.solved, c.lopo_cr_mm, c.lopo_tre_mm, c.cross_cr_mm, c.cross_tre_mm,
                shared(1, c.offset_mm, "mm", 1.0), shared(2, c.lag_s, "ms", 1e3),
                c.frames, c.frames_dropped, c.rejected
            ));
        }
        if limit.is_some_and(|n| seen >= n) {
            break;
        }
    }
    Ok(seen)
}
