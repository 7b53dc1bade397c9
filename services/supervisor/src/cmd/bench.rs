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

use super::bench_node::{Arrival, RelayCpu, Sent, WaitMode, END, PATHS};
use crate::bench::latency::{corrected, latency_histogram, p50, separability, LatencySummary};
use crate::bench::placement::Placement;
use crate::bench::sweep::{figures, print_tables, write_hlog, Added, BenchReport, Row, CDF_QUANTILES};
use anyhow::{bail, Context, Result};
use cotbus_interceptor::{build_policy, Context as PolicyContext, PolicySpec};
use hdrhistogram::Histogram;
use ipc_schema::bus::ConstellationId;
use ipc_schema::vocab::Vocab;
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
        p.apply(&payload, PolicyContext::first(k, 0), vocab)?;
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
) -> Result<(Vec<Arrival>, Sent, RelayCpu)> {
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
    let relay_out = dir.join("relay.json");
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs)?;
    let tag = format!("{wait_name}-{}", policy.replace([':', ',', '=', '/'], "_"));
    let ready_limit = Duration::from_secs(20);
    let result = (|| -> Result<(Vec<Arrival>, Sent, RelayCpu)> {
        let (mut sink, out) =
            spawn_node(&common("sink", Some(&sink_out)), "sink", &logs.join(format!("{tag}-sink.log")))?;
        await_ready(&mut sink, out, ready_limit)?;
        let (mut relay, out) =
            spawn_node(&common("relay", Some(&relay_out)), "relay", &logs.join(format!("{tag}-relay.log")))?;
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
        let cpu: RelayCpu =
            serde_json::from_slice(&std::fs::read(&relay_out)?).context("reading the relay's record")?;
        Ok((arrivals, sent, cpu))
    })();
    let _ = std::fs::remove_file(&sink_out);
    let _ = std::fs::remove_file(&source_out);
    let _ = std::fs::remove_file(&relay_out);
    for socket in [uds.clone(), uds.with_extension("relay"), uds.with_extension("relayed")] {
        let _ = std::fs::remove_file(socket);
    }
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
            let (arrivals, sent, cpu) = run_phase(req, &placement, wait, policy, &samples, &periods, &req.out)?;
            let per = |ns: u64, n: u64| ns.checked_div(n).unwrap_or(0);
            let (iceoryx2_cpu, uds_cpu) =
                (per(cpu.iceoryx2_cpu_ns, cpu.iceoryx2_messages), per(cpu.uds_cpu_ns, cpu.uds_messages));
            let by_cell = cells(&arrivals);
            for (k, &n) in req.payloads.iter().enumerate() {
                let interval = periods[k] * 1000 * PATHS.len() as u64;
                for (p, path) in PATHS.iter().enumerate() {
                    let sent_n = sent.counts.iter().find(|c| c.0 == p as u8 && c.1 == n as u32).map_or(0, |c| c.2);
                    let empty = Cell::default();
                    let cell = by_cell.get(&(p as u8, n as u32)).unwrap_or(&empty);
                    let h = corrected(&cell.latencies, interval);
                    write_hlog(&req.out, &wait_name, path, policy, n, &h)?;
                    let relayed = matches!(*path, "intercepted" | "signed");
                    let row_policy = if relayed { policy.clone() } else { "none".into() };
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
                let signed = by_cell.get(&(2, n as u32));
                let uds = by_cell.get(&(3, n as u32));
                let uds_relay = by_cell.get(&(5, n as u32));
                if let (Some(d), Some(i), Some(sg), Some(u), Some(ur)) = (direct, inter, signed, uds, uds_relay) {
                    let hd = corrected(&d.latencies, interval);
                    let hi = corrected(&i.latencies, interval);
                    let hs = corrected(&sg.latencies, interval);
                    let (hu, hur) = (corrected(&u.latencies, interval), corrected(&ur.latencies, interval));
                    let added_at = |a: &Histogram<u64>, b: &Histogram<u64>, q: f64| {
                        a.value_at_quantile(q) as i64 - b.value_at_quantile(q) as i64
                    };
                    added.push(Added {
                        policy: policy.clone(),
                        payload_tokens: n,
                        wait: wait_name.clone(),
                        added_p50_ns: added_at(&hi, &hd, 0.5),
                        added_p99_ns: added_at(&hi, &hd, 0.99),
                        signing_added_p50_ns: added_at(&hs, &hi, 0.5),
                        signing_added_p99_ns: added_at(&hs, &hi, 0.99),
                        uds_relay_added_p50_ns: added_at(&hur, &hu, 0.5),
                        uds_relay_added_p99_ns: added_at(&hur, &hu, 0.99),
                        relay_cpu_ns_per_message: iceoryx2_cpu,
                        uds_relay_cpu_ns_per_message: uds_cpu,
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
    let work = crate::bench::work::measure(&req.payloads, req.samples);
    let report = BenchReport { rows, added, periods_us, placement, work, wall_s: started.elapsed().as_secs_f64() };
    std::fs::write(req.out.join("summary.json"), serde_json::to_string_pretty(&report)?)?;
    figures(&report, &req.out)?;
    if req.json {
        for r in &report.rows {
            println!("{}", serde_json::to_string(r)?);
        }
    } else {
        print_tables(&report);
        crate::bench::work::print_table(&report.work);
        println!("wrote {}/summary.json, hdr/*.hlog and figures ({:.0} s)", req.out.display(), report.wall_s);
    }
    Ok(())
}
