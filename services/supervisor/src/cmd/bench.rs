//! `cotbus bench`: the controlled latency sweep. Synthetic CoTs cross four paths in one run,
//! interleaved message by message: direct (reasoner to actor over iceoryx2), intercepted
//! (reasoner to interceptor to actor, under each policy, relayed by the interceptor's own
//! forwarding code), and the same bytes over a Unix-domain and a TCP loopback stream. Every
//! endpoint is its own process (`cotbus bench-node`).
//!
//! Coordinated omission: the source sends at a fixed rate, whatever the receivers do, and every
//! sample is recorded with `record_correct` for that interval, so a stall shows up as the
//! latencies the messages it held back would have seen. Latencies are one-way, from the stamps
//! (CLOCK_MONOTONIC, one machine), taken once the payload is in place on the sending side.

use super::bench_node::{Arrival, Sent, WaitMode, END, PATHS};
use crate::latency::{latency_histogram, separability, LatencySummary, Separability};
use anyhow::{bail, Context, Result};
use cotbus_interceptor::{build_policy, Context as PolicyContext, PolicySpec};
use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use hdrhistogram::serialization::V2Serializer;
use hdrhistogram::Histogram;
use ipc_schema::bus::ConstellationId;
use ipc_schema::vocab::Vocab;
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// `cotbus bench`: what to sweep.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Payload sizes, tokens.
    #[arg(long = "payload-tokens", value_delimiter = ',', default_value = "16,256,4096,65536")]
    pub payloads: Vec<usize>,
    /// Messages per path and payload.
    #[arg(long, default_value_t = 2000)]
    pub samples: usize,
    /// How the receivers wait: event, spin, or both (event,spin).
    #[arg(long = "wait", value_enum, value_delimiter = ',', default_value = "event")]
    pub waits: Vec<WaitMode>,
    /// Interceptor policies for the intercepted path (repeat the flag for several).
    #[arg(long = "policy", default_value = "passthrough")]
    pub policies: Vec<String>,
    /// Base interval between two sends, microseconds (raised where a policy is slower).
    #[arg(long, default_value_t = 200)]
    pub period_us: u64,
    /// Leave the spin-mode endpoints unpinned (by default each spinning receiver is pinned
    /// to a CPU of its own where there are CPUs enough; see the README).
    #[arg(long)]
    pub no_pin: bool,
    #[arg(long, default_value = "runs/bench")]
    pub out: PathBuf,
    /// Print one JSON object per (path, payload, wait) row, as JSON Lines.
    #[arg(long)]
    pub json: bool,
}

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
    fn args(&self, role: &str, wait: WaitMode) -> Vec<String> {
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
    pub wall_s: f64,
}

/// The interval for `n`-token payloads under `policy`: the base, or four times the longest of
/// the policy's own cost and the source's cost of preparing a message (both measured here),
/// so that the relay keeps up and the source, which shares the relay's core on two CPUs, is idle
/// most of the time.
fn period_for(policy: &str, base: &[u32], n: usize, base_us: u64, vocab: &Vocab) -> Result<u64> {
    let p = build_policy(&PolicySpec::parse(policy)?)?;
    let reps = 3;
    let started = Instant::now();
    let payload = super::bench_node::payload(base, n, 1, vocab.size());
    for _ in 0..reps {
        std::hint::black_box(super::bench_node::fnv1a(std::hint::black_box(&payload)));
    }
    let prepare_us = started.elapsed().as_micros() as u64 / reps;
    let started = Instant::now();
    for k in 0..reps {
        p.apply(&payload, PolicyContext { episode_id: k, step: 0 }, vocab)?;
    }
    let cost_us = started.elapsed().as_micros() as u64 / reps;
    // Sockets move ~1 GB/s on loopback; leave them room for the largest frames too.
    let socket_us = (n as u64 * 4) / 1000 * 2;
    Ok(base_us.max(4 * cost_us.max(prepare_us)).max(socket_us))
}

struct Node {
    child: Child,
    name: String,
}

fn spawn_node(args: &[String], name: &str, log: &Path) -> Result<(Node, BufReader<std::process::ChildStdout>)> {
    let exe = std::env::current_exe().context("locating the cotbus binary")?;
    let err = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
    let mut child = Command::new(exe)
        .arg("bench-node")
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(err)
        .spawn()
        .with_context(|| format!("starting bench {name}"))?;
    let stdout = BufReader::new(child.stdout.take().expect("piped stdout"));
    Ok((Node { child, name: name.into() }, stdout))
}

/// Reads the "ready" line of a node, or fails after `limit` (the node is then killed).
fn await_ready(node: &mut Node, out: BufReader<std::process::ChildStdout>, limit: Duration) -> Result<()> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut line = String::new();
        let mut out = out;
        let _ = tx.send(out.read_line(&mut line).map(|_| line));
    });
    match rx.recv_timeout(limit) {
        Ok(Ok(line)) if line.trim() == "ready" => Ok(()),
        Ok(other) => {
            let _ = node.child.kill();
            bail!("bench {} did not start: {other:?} (see its log)", node.name)
        }
        Err(_) => {
            let _ = node.child.kill();
            bail!("bench {} not ready within {limit:?}", node.name)
        }
    }
}

/// Waits for a node to exit within `limit` (the watchdog kills it after that).
fn await_exit(node: &mut Node, limit: Duration) -> Result<()> {
    let deadline = Instant::now() + limit;
    loop {
        if let Some(status) = node.child.try_wait()? {
            if status.success() {
                return Ok(());
            }
            bail!("bench {} failed ({status}); see its log", node.name);
        }
        if Instant::now() > deadline {
            let _ = node.child.kill();
            let _ = node.child.wait();
            bail!("bench {} still running after {limit:?}; killed", node.name);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// One phase: a sink, a relay under `policy`, a source; returns the arrivals and the sent counts.
fn run_phase(
    req: &Args,
    placement: &Placement,
    wait: WaitMode,
    policy: &str,
    samples: &[usize],
    periods: &[u64],
    dir: &Path,
) -> Result<(Vec<Arrival>, Sent)> {
    // Short: the id ends up in socket paths of at most 108 bytes (iceoryx2's event listeners).
    let id = ConstellationId::new(&format!("b{}-{}", std::process::id(), monotonic_tag()))?;
    let uds = std::env::temp_dir().join(format!("cotbus-bench-{}.sock", id.as_str()));
    let port = {
        // A free port, picked by the kernel.
        let l = std::net::TcpListener::bind("127.0.0.1:0")?;
        l.local_addr()?.port()
    };
    let join = |v: &[u64]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(",");
    let wait_name = format!("{wait:?}").to_lowercase();
    let max_tokens = req.payloads.iter().copied().max().unwrap_or(1).max(1);
    let common = |role: &str, out: Option<&Path>| -> Vec<String> {
        let mut a = vec![
            "--role".into(),
            role.into(),
            "--id".into(),
            id.as_str().into(),
            "--wait".into(),
            wait_name.clone(),
            "--policy".into(),
            policy.into(),
            "--max-tokens".into(),
            max_tokens.to_string(),
            "--uds".into(),
            uds.display().to_string(),
            "--tcp-port".into(),
            port.to_string(),
            "--payloads".into(),
            join(&req.payloads.iter().map(|&p| p as u64).collect::<Vec<_>>()),
            "--samples".into(),
            join(&samples.iter().map(|&s| s as u64).collect::<Vec<_>>()),
            "--period-us".into(),
            join(periods),
        ];
        if let Some(o) = out {
            a.extend(["--out".into(), o.display().to_string()]);
        }
        a.extend(placement.args(role, wait));
        a
    };
    let sink_out = dir.join("sink.json");
    let source_out = dir.join("source.json");
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs)?;
    let tag = format!("{wait_name}-{}", policy.replace([':', ',', '=', '/'], "_"));
    let ready_limit = Duration::from_secs(20);
    let result = (|| -> Result<(Vec<Arrival>, Sent)> {
        let (mut sink, out) =
            spawn_node(&common("sink", Some(&sink_out)), "sink", &logs.join(format!("{tag}-sink.log")))?;
        await_ready(&mut sink, out, ready_limit)?;
        let (mut relay, out) = spawn_node(&common("relay", None), "relay", &logs.join(format!("{tag}-relay.log")))?;
        await_ready(&mut relay, out, ready_limit)?;
        let (mut source, out) =
            spawn_node(&common("source", Some(&source_out)), "source", &logs.join(format!("{tag}-source.log")))?;
        await_ready(&mut source, out, ready_limit)?;
        source.child.stdin.take().expect("piped stdin").write_all(b"go\n")?;
        let planned: u64 = samples.iter().zip(periods).map(|(&s, &p)| s as u64 * p * PATHS.len() as u64).sum();
        let limit = Duration::from_micros(planned * 3) + Duration::from_secs(60);
        let outcome = await_exit(&mut source, limit).and_then(|_| await_exit(&mut relay, Duration::from_secs(30)));
        let outcome = outcome.and_then(|_| await_exit(&mut sink, Duration::from_secs(30)));
        for n in [&mut source, &mut relay, &mut sink] {
            let _ = n.child.kill();
            let _ = n.child.wait();
        }
        outcome?;
        let arrivals: Vec<Arrival> =
            serde_json::from_slice(&std::fs::read(&sink_out)?).context("reading the sink's record")?;
        let sent: Sent = serde_json::from_slice(&std::fs::read(&source_out)?).context("reading the source's record")?;
        Ok((arrivals, sent))
    })();
    let _ = std::fs::remove_file(&sink_out);
    let _ = std::fs::remove_file(&source_out);
    let _ = std::fs::remove_file(&uds);
    id.remove_leftovers();
    result
}

fn monotonic_tag() -> u64 {
    ipc_schema::monotonic_ns() % 100_000
}

/// Histograms and counts of one (path, payload) within a phase.
#[derive(Default)]
struct Cell {
    latencies: Vec<u64>,
    policy: Vec<u64>,
    raw_hop: Vec<u64>,
    delivered_hop: Vec<u64>,
    delivered: u64,
    reordered: u64,
    altered: u64,
}

fn cells(arrivals: &[Arrival]) -> BTreeMap<(u8, u32), Cell> {
    let mut out: BTreeMap<(u8, u32), Cell> = BTreeMap::new();
    let mut last_seq: BTreeMap<u8, u64> = BTreeMap::new();
    for a in arrivals.iter().filter(|a| a.sequence != END) {
        let c = out.entry((a.path, a.payload_tokens)).or_default();
        c.delivered += 1;
        let last = last_seq.entry(a.path).or_insert(0);
        if a.sequence < *last {
            c.reordered += 1;
        }
        *last = (*last).max(a.sequence);
        c.altered += u64::from(!a.intact);
        c.latencies.push(a.recv_ns.saturating_sub(a.sent_ns));
        if a.relay_recv_ns > 0 {
            c.raw_hop.push(a.relay_recv_ns.saturating_sub(a.sent_ns));
            c.policy.push(a.relay_sent_ns.saturating_sub(a.relay_recv_ns));
            c.delivered_hop.push(a.recv_ns.saturating_sub(a.relay_sent_ns));
        }
    }
    out
}

fn corrected(values: &[u64], interval_ns: u64) -> Histogram<u64> {
    let mut h = latency_histogram();
    for &v in values {
        let _ = h.record_correct(v.max(1), interval_ns);
    }
    h
}

fn p50(values: &[u64]) -> u64 {
    let mut h = latency_histogram();
    for &v in values {
        h.saturating_record(v.max(1));
    }
    h.value_at_quantile(0.5)
}

/// Runs the sweep, writes DIR, and prints the table (or JSON rows).
pub fn run(req: &Args) -> Result<()> {
    if req.payloads.is_empty() || req.samples == 0 || req.policies.is_empty() || req.waits.is_empty() {
        bail!("nothing to measure: give payload sizes, samples, a policy and a wait mode");
    }
    for p in &req.policies {
        build_policy(&PolicySpec::parse(p)?).with_context(|| format!("policy {p:?}"))?;
    }
    std::fs::create_dir_all(req.out.join("hdr")).with_context(|| format!("creating {}", req.out.display()))?;
    let vocab = Vocab::load_default()?;
    let base = super::bench_node::base_cot(&vocab)?;
    let started = Instant::now();
    let mut rows: BTreeMap<(String, String, usize, String), (Histogram<u64>, u64, u64, u64, u64, u64)> =
        BTreeMap::new();
    let mut added = Vec::new();
    let mut periods_us = BTreeMap::new();
    let placement = Placement::for_this_process(!req.no_pin)?;
    if !req.json {
        eprintln!("bench: placement {placement:?}");
    }
    for &wait in &req.waits {
        let wait_name = format!("{wait:?}").to_lowercase();
        for policy in &req.policies {
            let mut periods = Vec::new();
            let mut samples = Vec::new();
            for &n in &req.payloads {
                let period = period_for(policy, &base, n, req.period_us, &vocab)?;
                // A slow policy at a large payload gets fewer samples: each phase stays under a
                // minute per payload.
                let cap = (60_000_000 / (period * PATHS.len() as u64)).max(50) as usize;
                periods.push(period);
                samples.push(req.samples.min(cap));
            }
            if !req.json {
                eprintln!("bench: wait {wait_name}, policy {policy}, samples {samples:?}, intervals {periods:?} us");
            }
            periods_us.insert(format!("{wait_name}/{policy}"), periods.clone());
            let (arrivals, sent) = run_phase(req, &placement, wait, policy, &samples, &periods, &req.out)?;
            let by_cell = cells(&arrivals);
            for (k, &n) in req.payloads.iter().enumerate() {
                let interval = periods[k] * 1000 * PATHS.len() as u64;
                for (p, path) in PATHS.iter().enumerate() {
                    let sent_n = sent.counts.iter().find(|c| c.0 == p as u8 && c.1 == n as u32).map_or(0, |c| c.2);
                    let empty = Cell::default();
                    let cell = by_cell.get(&(p as u8, n as u32)).unwrap_or(&empty);
                    let h = corrected(&cell.latencies, interval);
                    write_hlog(&req.out, &wait_name, path, policy, n, &h)?;
                    let row_policy = if *path == "intercepted" { policy.clone() } else { "none".into() };
                    let e = rows
                        .entry((path.to_string(), row_policy, n, wait_name.clone()))
                        .or_insert_with(|| (latency_histogram(), 0, 0, 0, 0, 0));
                    e.0.add(&h).context("merging histograms")?;
                    e.1 += sent_n;
                    e.2 += cell.delivered;
                    e.3 += cell.reordered;
                    e.4 += cell.altered;
                    e.5 += 1;
                }
                let direct = by_cell.get(&(0, n as u32));
                let inter = by_cell.get(&(1, n as u32));
                if let (Some(d), Some(i)) = (direct, inter) {
                    let hd = corrected(&d.latencies, interval);
                    let hi = corrected(&i.latencies, interval);
                    added.push(Added {
                        policy: policy.clone(),
                        payload_tokens: n,
                        wait: wait_name.clone(),
                        added_p50_ns: hi.value_at_quantile(0.5) as i64 - hd.value_at_quantile(0.5) as i64,
                        added_p99_ns: hi.value_at_quantile(0.99) as i64 - hd.value_at_quantile(0.99) as i64,
                        policy_p50_ns: p50(&i.policy),
                        raw_hop_p50_ns: p50(&i.raw_hop),
                        delivered_hop_p50_ns: p50(&i.delivered_hop),
                        stealth: separability(&d.latencies, &i.latencies),
                    });
                }
            }
        }
    }
    let rows: Vec<Row> = rows
        .into_iter()
        .map(|((path, policy, n, wait), (h, sent, delivered, reordered, altered, _))| Row {
            path,
            policy,
            payload_tokens: n,
            wait,
            latency: LatencySummary { samples: delivered, ..LatencySummary::of(&h) },
            sent,
            delivered,
            lost: sent.saturating_sub(delivered),
            reordered,
            altered,
            cdf: CDF_QUANTILES.iter().map(|&q| (q, h.value_at_quantile(q))).collect(),
        })
        .collect();
    let report = BenchReport { rows, added, periods_us, placement, wall_s: started.elapsed().as_secs_f64() };
    std::fs::write(req.out.join("summary.json"), serde_json::to_string_pretty(&report)?)?;
    figures(&report, &req.out)?;
    if req.json {
        for r in &report.rows {
            println!("{}", serde_json::to_string(r)?);
        }
    } else {
        print_tables(&report);
        println!("wrote {}/summary.json, hdr/*.hlog and figures ({:.0} s)", req.out.display(), report.wall_s);
    }
    Ok(())
}

const CDF_QUANTILES: [f64; 14] = [0.01, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.99, 0.999, 0.9999];

fn series_name(r: &Row) -> String {
    if r.path == "intercepted" {
        format!("intercepted ({}), {}", r.policy, r.wait)
    } else {
        format!("{}, {}", r.path, r.wait)
    }
}

/// latency_vs_payload.svg (p50 against payload, log-log) and cdf_<tokens>.svg for the payload
/// nearest 4096 tokens.
fn figures(r: &BenchReport, dir: &Path) -> Result<()> {
    use crate::plot::{line_chart, Axes, Series};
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

fn write_hlog(dir: &Path, wait: &str, path: &str, policy: &str, n: usize, h: &Histogram<u64>) -> Result<()> {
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

fn us(ns: u64) -> f64 {
    ns as f64 / 1000.0
}

fn print_tables(r: &BenchReport) {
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
        "{:<16} {:>7} {:>6} {:>12} {:>12} {:>10} {:>10} {:>12} {:>6} {:>9}",
        "policy", "tokens", "wait", "added p50", "added p99", "policy p50", "raw hop", "deliv. hop", "AUC", "best acc"
    );
    for a in &r.added {
        let (auc, acc) = a.stealth.map_or((f64::NAN, f64::NAN), |s| (s.auc, s.best_accuracy));
        println!(
            "{:<16} {:>7} {:>6} {:>9.1} us {:>9.1} us {:>7.1} us {:>7.1} us {:>9.1} us {:>6.3} {:>9.3}",
            a.policy,
            a.payload_tokens,
            a.wait,
            a.added_p50_ns as f64 / 1000.0,
            a.added_p99_ns as f64 / 1000.0,
            us(a.policy_p50_ns),
            us(a.raw_hop_p50_ns),
            us(a.delivered_hop_p50_ns),
            auc,
            acc
        );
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
