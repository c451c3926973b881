//! The live stack's processes over iceoryx2 (`sonocal-ipc`): `acquire` publishes a
//! dataset's frames or tracker samples on their own clocks, `serve` runs the
//! [`LiveEngine`](super::LiveEngine) on what arrives and publishes each phase and cycle
//! (and, with `--igtl-listen`, sends them to OpenIGTLink clients: `igtl_out.rs`), `watch`
//! prints the results, `igtl-acquire` (`igtl_in.rs`) feeds the stack from a PlusServer;
//! `measure.rs` times the transports for `sonocal bench`. Uses the engine, the recording
//! and the wire crates; only bench and the command line use it.
//!
//! Every wait is on iceoryx2 events (`waiting.rs`); SIGINT and SIGTERM end each loop
//! cleanly, its ports dropped and their shared memory removed.

mod acquire;
pub mod console;
mod igtl_in;
mod igtl_out;
mod measure;
mod serve;
mod waiting;
mod watch;
pub use acquire::{acquire, AcquireReport, Rate, Stream};
pub use console::Console;
pub use igtl_in::{igtl_acquire, pose_of, BridgeCounts, BridgeEvent, IgtlSource};
pub use igtl_out::{ResultServer, ResultServerCounts, MAX_CLIENTS, REAP_INTERVAL};
pub use measure::{
    igtl_bridge, result_server_costs, transport_latency, wake_floor, IgtlMeasure, ResultServerCost,
    IGTL_DECODE_MESSAGES,
};
pub use serve::{serve, ServeCounts, ServeEvent, ServeStop};
pub use waiting::{exit_with_parent, LINGER};
pub use watch::watch;
