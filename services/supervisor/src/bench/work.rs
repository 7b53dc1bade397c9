//! What signing a CoT and verifying it cost on their own: the reasoner's HMAC-SHA256 over the
//! message before it sends, the actor's check after it receives, timed in this process on one
//! core. The sweep's `signed` path measures the same two inside the relayed hop, beside the
//! unsigned `intercepted` path of the same phase.

use super::latency::latency_histogram;
use ipc_schema::messages::TokenHeader;
use ipc_schema::sign::{SigningKey, KEY_LEN};
use serde::Serialize;
use std::time::Instant;

/// The cost of signing and verifying a CoT of one size, nanoseconds.
#[derive(Debug, Clone, Serialize)]
pub struct SigningCost {
    pub payload_tokens: usize,
    pub samples: usize,
    pub sign_p50_ns: u64,
    pub sign_p99_ns: u64,
    pub verify_p50_ns: u64,
    pub verify_p99_ns: u64,
}

/// Times `samples` signatures and verifications of a CoT of each size in `payloads`.
pub fn measure(payloads: &[usize], samples: usize) -> Vec<SigningCost> {
    let key = SigningKey::from_bytes([0x5a; KEY_LEN]);
    payloads
        .iter()
        .map(|&n| {
            let tokens: Vec<u32> = (0..n as u32).map(|i| i.wrapping_mul(2_654_435_761) % 1024).collect();
            let (mut sign, mut verify) = (latency_histogram(), latency_histogram());
            for s in 0..samples.max(1) {
                let mut header =
                    TokenHeader { episode_id: 1, step: s as u32, sequence: s as u64, ..TokenHeader::default() };
                let t0 = Instant::now();
                key.sign_cot(&mut header, &tokens);
                let t1 = Instant::now();
                let ok = key.verify_cot(&header, &tokens, 1, s as u32);
                let t2 = Instant::now();
                assert!(ok, "a fresh signature must verify");
                sign.saturating_record((t1 - t0).as_nanos().max(1) as u64);
                verify.saturating_record((t2 - t1).as_nanos().max(1) as u64);
            }
            SigningCost {
                payload_tokens: n,
                samples: samples.max(1),
                sign_p50_ns: sign.value_at_quantile(0.5),
                sign_p99_ns: sign.value_at_quantile(0.99),
                verify_p50_ns: verify.value_at_quantile(0.5),
                verify_p99_ns: verify.value_at_quantile(0.99),
            }
        })
        .collect()
}

/// Prints the costs as a table.
pub fn print_table(costs: &[SigningCost]) {
    println!("\nsigning (reasoner) and verifying (actor) a CoT, HMAC-SHA256, one core, us:");
    println!("{:>7} {:>9} {:>9} {:>9} {:>9}", "tokens", "sign p50", "sign p99", "verif p50", "verif p99");
    for c in costs {
        let us = |ns: u64| ns as f64 / 1000.0;
        println!(
            "{:>7} {:>9.2} {:>9.2} {:>9.2} {:>9.2}",
            c.payload_tokens,
            us(c.sign_p50_ns),
            us(c.sign_p99_ns),
            us(c.verify_p50_ns),
            us(c.verify_p99_ns)
        );
    }
}
