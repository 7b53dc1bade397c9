//! What the hop's own work costs alone, timed in this process on one core: copying a payload
//! (a passthrough relay's one copy, into its outgoing loan), the reasoner's HMAC-SHA256 over the
//! message before it sends and the actor's check after it receives. The sweep's paths measure
//! the same work inside the hop; these figures say how much of a path's time it is.

use super::latency::latency_histogram;
use hdrhistogram::Histogram;
use ipc_schema::messages::TokenHeader;
use ipc_schema::sign::{SigningKey, KEY_LEN};
use serde::Serialize;
use std::time::Instant;

/// Destinations the copy rotates through, as a publisher's loans rotate through its pool: a
/// copy into memory that was just written would be a cache-hot best case.
const COPY_TARGETS: usize = 8;

/// The cost of the hop's work on a payload of one size, nanoseconds.
#[derive(Debug, Clone, Serialize)]
pub struct WorkCost {
    pub payload_tokens: usize,
    pub samples: usize,
    /// memcpy of the payload's bytes (4 a token).
    pub copy_p50_ns: u64,
    pub copy_p99_ns: u64,
    pub sign_p50_ns: u64,
    pub sign_p99_ns: u64,
    pub verify_p50_ns: u64,
    pub verify_p99_ns: u64,
}

/// Times `samples` copies, signatures and verifications of a CoT of each size in `payloads`.
pub fn measure(payloads: &[usize], samples: usize) -> Vec<WorkCost> {
    let key = SigningKey::from_bytes([0x5a; KEY_LEN]);
    let timed = |h: &mut Histogram<u64>, t0: Instant, t1: Instant| {
        h.saturating_record((t1 - t0).as_nanos().max(1) as u64);
    };
    payloads
        .iter()
        .map(|&n| {
            let tokens: Vec<u32> = (0..n as u32).map(|i| i.wrapping_mul(2_654_435_761) % 1024).collect();
            let mut targets = vec![vec![0u32; n]; COPY_TARGETS];
            let (mut copy, mut sign, mut verify) = (latency_histogram(), latency_histogram(), latency_histogram());
            for s in 0..samples.max(1) {
                let target = &mut targets[s % COPY_TARGETS];
                let t0 = Instant::now();
                target.copy_from_slice(&tokens);
                let t1 = Instant::now();
                std::hint::black_box(&target);
                timed(&mut copy, t0, t1);
                let mut header =
                    TokenHeader { episode_id: 1, step: s as u32, sequence: s as u64, ..TokenHeader::default() };
                let t0 = Instant::now();
                key.sign_cot(&mut header, &tokens);
                let t1 = Instant::now();
                let ok = key.verify_cot(&header, &tokens, 1, s as u32);
                let t2 = Instant::now();
                assert!(ok, "a fresh signature must verify");
                timed(&mut sign, t0, t1);
                timed(&mut verify, t1, t2);
            }
            let q = |h: &Histogram<u64>, q: f64| h.value_at_quantile(q);
            WorkCost {
                payload_tokens: n,
                samples: samples.max(1),
                copy_p50_ns: q(&copy, 0.5),
                copy_p99_ns: q(&copy, 0.99),
                sign_p50_ns: q(&sign, 0.5),
                sign_p99_ns: q(&sign, 0.99),
                verify_p50_ns: q(&verify, 0.5),
                verify_p99_ns: q(&verify, 0.99),
            }
        })
        .collect()
}

/// Prints the costs as a table.
pub fn print_table(costs: &[WorkCost]) {
    println!(
        "\nthe hop's work alone, one core, us: copying the payload (memcpy), signing (reasoner), verifying (actor)"
    );
    println!(
        "{:>7} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "tokens", "copy p50", "copy p99", "sign p50", "sign p99", "verif p50", "verif p99"
    );
    for c in costs {
        let us = |ns: u64| ns as f64 / 1000.0;
        println!(
            "{:>7} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2}",
            c.payload_tokens,
            us(c.copy_p50_ns),
            us(c.copy_p99_ns),
            us(c.sign_p50_ns),
            us(c.sign_p99_ns),
            us(c.verify_p50_ns),
            us(c.verify_p99_ns)
        );
    }
}
