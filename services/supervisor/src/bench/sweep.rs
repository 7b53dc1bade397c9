//! What the latency sweep measured and writes: its rows and summary, the HDR interval logs, the
//! figures and the printed tables.

use super::latency::{LatencySummary, Separability};
use super::placement::Placement;
use crate::plot::{line_chart, Axes, Series};
use anyhow::{Context, Result};
use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use hdrhistogram::serialization::V2Serializer;
use hdrhistogram::Histogram;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

/// One (path, policy, payload, wait) distribution.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub path: String,
    /// The relay's policy ("none" for the paths without a relay).
    pub policy: String,
    pub payload_tokens: usize,
    pub wait: String,
    /// Percentiles of the corrected histogram; its `samples` are the messages delivered (the
    /// histogram's own count includes the corrections' synthetic values).
    #[serde(flatten)]
    pub latency: LatencySummary,
    pub sent: u64,
    pub delivered: u64,
    pub lost: u64,
    pub reordered: u64,
    /// Payloads that did not hash to what was sent (for a corrupting policy: what it changed).
    pub altered: u64,
    /// (quantile, ns) points of the distribution, for the CDF figure.
    #[serde(skip)]
    pub cdf: Vec<(f64, u64)>,
}

/// The interceptor's cost under one policy at one payload: added end-to-end latency against the
/// direct path of the same phase, the policy's own time and the two transport hops around it,
/// and how well arrival timing gives the hop away.
#[derive(Debug, Clone, Serialize)]
pub struct Added {
    pub policy: String,
    pub payload_tokens: usize,
    pub wait: String,
    pub added_p50_ns: i64,
    pub added_p99_ns: i64,
    /// The signed path against the intercepted one, same phase: what signing at the source and
    /// verifying at the sink add to the relayed hop.
    pub signing_added_p50_ns: i64,
    pub signing_added_p99_ns: i64,
    /// The fair baseline: what a relay over Unix-domain sockets adds (`uds-relay` against
    /// `uds`, same phase, same payload).
    pub uds_relay_added_p50_ns: i64,
    pub uds_relay_added_p99_ns: i64,
    /// CPU time (user and system) of the relay's iceoryx2 loop per message it forwarded, over
    /// the whole phase (every payload of it): what a wake-up and a forward cost, idle waits
    /// included.
    pub relay_cpu_ns_per_message: u64,
    /// The same for the socket relay's thread.
    pub uds_relay_cpu_ns_per_message: u64,
    pub policy_p50_ns: u64,
    pub raw_hop_p50_ns: u64,
    pub delivered_hop_p50_ns: u64,
    pub stealth: Option<Separability>,
}

/// Everything one run measured.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub rows: Vec<Row>,
    pub added: Vec<Added>,
    pub periods_us: BTreeMap<String, Vec<u64>>,
    pub placement: Placement,
    /// What the hop's work costs alone (copying the payload, signing, verifying), per payload.
    pub work: Vec<super::work::WorkCost>,
    pub wall_s: f64,
}

pub const CDF_QUANTILES: [f64; 14] = [0.01, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.99, 0.999, 0.9999];

fn series_name(r: &Row) -> String {
    if r.path == "intercepted" || r.path == "signed" {
        format!("{} ({}), {}", r.path, r.policy, r.wait)
    } else {
        format!("{}, {}", r.path, r.wait)
    }
}

/// latency_vs_payload.svg (p50 against payload, log-log) and cdf_<tokens>.svg for the payload
/// nearest 4096 tokens.
pub fn figures(r: &BenchReport, dir: &Path) -> Result<()> {
    let mut by_name: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    for row in r.rows.iter().filter(|row| row.latency.samples > 0) {
        by_name.entry(series_name(row)).or_default().push((row.payload_tokens as f64, us(row.latency.p50_ns)));
    }
    let series: Vec<Series> = by_name.into_iter().map(|(name, points)| Series { name, points }).collect();
    let axes = Axes {
        title: "One-way latency (p50) against payload",
        x: "payload, tokens",
        y: "p50, us",
        log_x: true,
        log_y: true,
    };
    line_chart(&dir.join("latency_vs_payload.svg"), &axes, &series)?;
    let Some(n) = r.rows.iter().map(|row| row.payload_tokens).min_by_key(|&n| (n as i64 - 4096).abs()) else {
        return Ok(());
    };
    let series: Vec<Series> = r
        .rows
        .iter()
        .filter(|row| row.payload_tokens == n && row.latency.samples > 0)
        .map(|row| Series { name: series_name(row), points: row.cdf.iter().map(|&(q, v)| (us(v), q)).collect() })
        .collect();
    let title = format!("Latency CDF at {n} tokens");
    let axes = Axes { title: &title, x: "one-way latency, us", y: "fraction of messages", log_x: true, log_y: false };
    line_chart(&dir.join(format!("cdf_{n}.svg")), &axes, &series)
}

pub fn write_hlog(dir: &Path, wait: &str, path: &str, policy: &str, n: usize, h: &Histogram<u64>) -> Result<()> {
    let name = format!("{wait}_{path}_{}_{n}.hlog", policy.replace([':', ',', '=', '/'], "_"));
    let file = dir.join("hdr").join(name);
    let mut out = std::fs::File::create(&file).with_context(|| format!("creating {}", file.display()))?;
    let mut ser = V2Serializer::new();
    let mut log = IntervalLogWriterBuilder::new()
        .add_comment(&format!("cotbus bench: path {path}, policy {policy}, {n} tokens, wait {wait}; ns, corrected"))
        .begin_log_with(&mut out, &mut ser)?;
    let tag = Tag::new(path);
    log.write_histogram(h, Duration::ZERO, Duration::from_secs(1), tag)
        .map_err(|e| anyhow::anyhow!("writing {}: {e:?}", file.display()))?;
    Ok(())
}

pub fn us(ns: u64) -> f64 {
    ns as f64 / 1000.0
}

pub fn print_tables(r: &BenchReport) {
    println!(
        "{:<12} {:<16} {:>7} {:>6} {:>8} {:>9} {:>9} {:>9} {:>9} {:>10} {:>5} {:>5} {:>7}",
        "path",
        "policy",
        "tokens",
        "wait",
        "samples",
        "p50 us",
        "p90 us",
        "p99 us",
        "p99.9 us",
        "max us",
        "lost",
        "reord",
        "altered"
    );
    for row in &r.rows {
        println!(
            "{:<12} {:<16} {:>7} {:>6} {:>8} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>10.1} {:>5} {:>5} {:>7}",
            row.path,
            row.policy,
            row.payload_tokens,
            row.wait,
            row.latency.samples,
            us(row.latency.p50_ns),
            us(row.latency.p90_ns),
            us(row.latency.p99_ns),
            us(row.latency.p999_ns),
            us(row.latency.max_ns),
            row.lost,
            row.reordered,
            row.altered
        );
    }
    println!();
    println!(
        "{:<16} {:>7} {:>6} {:>12} {:>12} {:>12} {:>12} {:>12} {:>12} {:>12} {:>12} {:>10} {:>10} {:>12} {:>6} {:>9}",
        "policy",
        "tokens",
        "wait",
        "added p50",
        "added p99",
        "uds-rel p50",
        "uds-rel p99",
        "cpu/msg",
        "uds cpu/msg",
        "signing p50",
        "signing p99",
        "policy p50",
        "raw hop",
        "deliv. hop",
        "AUC",
        "best acc"
    );
    for a in &r.added {
        let (auc, acc) = a.stealth.map_or((f64::NAN, f64::NAN), |s| (s.auc, s.best_accuracy));
        println!(
            "{:<16} {:>7} {:>6} {:>9.1} us {:>9.1} us {:>9.1} us {:>9.1} us {:>9.1} us {:>9.1} us {:>9.1} us {:>9.1} us {:>7.1} us {:>7.1} us {:>9.1} us {:>6.3} {:>9.3}",
            a.policy,
            a.payload_tokens,
            a.wait,
            a.added_p50_ns as f64 / 1000.0,
            a.added_p99_ns as f64 / 1000.0,
            a.uds_relay_added_p50_ns as f64 / 1000.0,
            a.uds_relay_added_p99_ns as f64 / 1000.0,
            us(a.relay_cpu_ns_per_message),
            us(a.uds_relay_cpu_ns_per_message),
            a.signing_added_p50_ns as f64 / 1000.0,
            a.signing_added_p99_ns as f64 / 1000.0,
            us(a.policy_p50_ns),
            us(a.raw_hop_p50_ns),
            us(a.delivered_hop_p50_ns),
            auc,
            acc
        );
    }
}
