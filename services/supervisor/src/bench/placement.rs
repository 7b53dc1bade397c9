//! Where the sweep's three endpoint processes run: CPU pinning for spinning receivers.

use super::WaitMode;
use anyhow::{Context, Result};
use serde::Serialize;

/// Where the three endpoints run in spin mode. Spinning receivers get a core of their own
/// where there are cores enough, so they are never descheduled: with three or more CPUs each
/// endpoint has one; with two, the sink (the end of every path) has one and the source shares
/// the relay's (the source sleeps between sends, so the relay has the core whenever a message
/// is in flight, after one context switch); with one, or unpinned, all share and spinning
/// receivers yield. Event mode is left to the scheduler, as the constellation's services are:
/// pinning a sleeping receiver makes every wake-up a cross-CPU one (about 50 us here).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Placement {
    pub source: Option<usize>,
    pub relay: Option<usize>,
    pub sink: Option<usize>,
    /// The relay shares its CPU with the source (so it yields while it spins).
    pub relay_shares: bool,
    /// The sink shares its CPU.
    pub sink_shares: bool,
    /// Where the sink's socket readers run: off the CPU its iceoryx2 loop spins on.
    pub sockets: Option<usize>,
}

impl Placement {
    /// The placement on `cpus`, the CPUs this process may run on.
    pub fn on(cpus: &[usize]) -> Placement {
        match cpus {
            [a, b, c, rest @ ..] => Placement {
                source: Some(*a),
                relay: Some(*b),
                sink: Some(*c),
                relay_shares: false,
                sink_shares: false,
                sockets: Some(rest.first().copied().unwrap_or(*a)),
            },
            [a, b] => Placement {
                source: Some(*a),
                relay: Some(*a),
                sink: Some(*b),
                relay_shares: true,
                sink_shares: false,
                sockets: Some(*a),
            },
            _ => Placement::unpinned(),
        }
    }

    pub fn unpinned() -> Placement {
        Placement { source: None, relay: None, sink: None, relay_shares: true, sink_shares: true, sockets: None }
    }

    /// The placement for this process: its allowed CPUs, or unpinned when `pin` is off.
    pub fn for_this_process(pin: bool) -> Result<Placement> {
        if !pin {
            return Ok(Placement::unpinned());
        }
        let set = nix::sched::sched_getaffinity(nix::unistd::Pid::from_raw(0)).context("reading the CPU affinity")?;
        let cpus: Vec<usize> = (0..nix::sched::CpuSet::count()).filter(|&c| set.is_set(c).unwrap_or(false)).collect();
        Ok(Placement::on(&cpus))
    }

    /// The bench-node arguments of `role`.
    pub fn args(&self, role: &str, wait: WaitMode) -> Vec<String> {
        if wait == WaitMode::Event {
            return Vec::new();
        }
        let (cpu, shares) = match role {
            // The source sleeps between sends; it never spins, so sharing is no concern of its.
            "source" => (self.source, false),
            "relay" => (self.relay, self.relay_shares),
            _ => (self.sink, self.sink_shares),
        };
        let mut a = Vec::new();
        if let Some(c) = cpu {
            a.extend(["--cpu".to_string(), c.to_string()]);
        }
        if shares {
            a.push("--share-core".into());
        }
        if let (Some(c), "sink") = (self.sockets, role) {
            a.extend(["--socket-cpu".to_string(), c.to_string()]);
        }
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn receivers_get_a_core_of_their_own_where_there_are_cores_enough() {
        let three = Placement::on(&[2, 5, 7, 9]);
        assert_eq!((three.source, three.relay, three.sink), (Some(2), Some(5), Some(7)));
        assert!(!three.relay_shares && !three.sink_shares);
        assert_eq!(three.args("relay", WaitMode::Spin), vec!["--cpu", "5"]);
        // Two CPUs: the sink alone, the relay beside the sleeping source (and so yielding).
        let two = Placement::on(&[0, 1]);
        assert_eq!((two.source, two.relay, two.sink), (Some(0), Some(0), Some(1)));
        assert_eq!(two.args("relay", WaitMode::Spin), vec!["--cpu", "0", "--share-core"]);
        assert_eq!(two.args("sink", WaitMode::Spin), vec!["--cpu", "1", "--socket-cpu", "0"]);
        // Waiting on events, placement is the scheduler's.
        assert!(two.args("sink", WaitMode::Event).is_empty());
        assert_eq!(three.sockets, Some(9));
        assert_eq!(Placement::on(&[0, 1, 2]).sockets, Some(0));
        // One CPU: nothing to gain from pinning; everyone yields.
        assert_eq!(Placement::on(&[3]), Placement::unpinned());
        assert_eq!(Placement::unpinned().args("sink", WaitMode::Spin), vec!["--share-core"]);
    }
}
