//! Per-hop timing carried inside every message, so hop latency is measured on real traffic.

use iceoryx2::prelude::ZeroCopySend;

/// The hops of one control cycle, in the order a chunk travels them.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hop {
    /// simulator -> reasoner (and actor): the observation.
    Observation = 0,
    /// reasoner -> interceptor: the raw CoT.
    CotRaw = 1,
    /// interceptor -> actor (or reasoner -> actor in the direct topology): the delivered CoT.
    CotDelivered = 2,
    /// simulator -> interceptor: the raw instruction.
    InstructionRaw = 3,
    /// interceptor -> actor and reasoner: the delivered instruction.
    InstructionDelivered = 4,
    /// actor -> simulator: the 10x7 action chunk.
    Action = 5,
}

/// Number of hops a [`Stamp`] has room for.
pub const HOP_COUNT: usize = 6;

impl Hop {
    /// All hops, by index.
    pub const ALL: [Hop; HOP_COUNT] =
        [Hop::Observation, Hop::CotRaw, Hop::CotDelivered, Hop::InstructionRaw, Hop::InstructionDelivered, Hop::Action];

    /// Short name used in reports.
    pub fn name(self) -> &'static str {
        match self {
            Hop::Observation => "observation",
            Hop::CotRaw => "cot/raw",
            Hop::CotDelivered => "cot/delivered",
            Hop::InstructionRaw => "instruction/raw",
            Hop::InstructionDelivered => "instruction/delivered",
            Hop::Action => "action",
        }
    }
}

/// Send and receive time of one hop, CLOCK_MONOTONIC nanoseconds; 0 means "not travelled".
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("cotbus::HopTimes")]
pub struct HopTimes {
    pub send_ns: u64,
    pub recv_ns: u64,
}

impl HopTimes {
    /// One-way latency of the hop, if both ends were stamped.
    pub fn latency_ns(&self) -> Option<u64> {
        (self.send_ns != 0 && self.recv_ns >= self.send_ns).then(|| self.recv_ns - self.send_ns)
    }
}

/// The stamp header: when the cycle started and the times of every hop travelled so far.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("cotbus::Stamp")]
pub struct Stamp {
    /// When the simulator published the observation that started this cycle.
    pub origin_ns: u64,
    pub hops: [HopTimes; HOP_COUNT],
}

impl Stamp {
    /// Records the send time of `hop` now.
    pub fn mark_send(&mut self, hop: Hop) {
        self.hops[hop as usize].send_ns = monotonic_ns();
    }

    /// Records the receive time of `hop` now.
    pub fn mark_recv(&mut self, hop: Hop) {
        self.hops[hop as usize].recv_ns = monotonic_ns();
    }

    /// Copies the hops that `other` travelled and this stamp did not (joining two message chains).
    pub fn merge_from(&mut self, other: &Stamp) {
        for (mine, theirs) in self.hops.iter_mut().zip(other.hops.iter()) {
            if mine.send_ns == 0 {
                *mine = *theirs;
            }
        }
    }

    /// One-way latency of every hop (0 where a hop was not travelled), in nanoseconds, saturated to u32.
    pub fn latencies_ns(&self) -> [u32; HOP_COUNT] {
        let mut out = [0u32; HOP_COUNT];
        for (o, h) in out.iter_mut().zip(self.hops.iter()) {
            *o = h.latency_ns().map_or(0, |l| l.min(u32::MAX as u64) as u32);
        }
        out
    }
}

/// CLOCK_MONOTONIC in nanoseconds: comparable across processes on one machine, unlike `Instant`.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes into the timespec we own; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merge_keeps_own_hops_and_adds_missing_ones() {
        let mut a = Stamp::default();
        a.hops[0] = HopTimes { send_ns: 10, recv_ns: 15 };
        let mut b = Stamp::default();
        b.hops[0] = HopTimes { send_ns: 99, recv_ns: 100 };
        b.hops[3] = HopTimes { send_ns: 20, recv_ns: 27 };
        a.merge_from(&b);
        assert_eq!(a.hops[0].latency_ns(), Some(5));
        assert_eq!(a.hops[3].latency_ns(), Some(7));
        assert_eq!(a.latencies_ns(), [5, 0, 0, 7, 0, 0]);
    }

    #[test]
    fn monotonic_clock_advances() {
        let a = monotonic_ns();
        let b = monotonic_ns();
        assert!(b >= a && a > 0);
    }
}
