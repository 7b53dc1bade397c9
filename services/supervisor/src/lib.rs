//! The `cotbus` supervisor and user CLI, in four wings:
//!
//! - [`operate`]: starts, watches and stops constellations, injects interceptor policies, runs
//!   episodes and records them with their provenance;
//! - [`analyse`]: the paper's statistics, reports and figures from the records;
//! - [`bench`]: the hop's latency histograms;
//! - [`lab`]: tools that run the world in process (demonstration rollouts; training and the
//!   other lab subcommands are in [`cmd`]);
//! - [`record`]: episode recordings, an MP4 and a Rerun timeline per episode.
//!
//! [`cmd`] holds one module per subcommand. The wings' modules are re-exported at the root
//! (`cotbus_supervisor::constellation`, ...), the paths the tests and other tools use.

pub mod analyse;
pub mod bench;
pub mod cmd;
pub mod lab;
pub mod operate;
pub mod record;

pub use analyse::{plot, report, stats};
pub use bench::latency;
pub use lab::collect;
pub use operate::{config, constellation, control, episodes, provenance, runtime};
