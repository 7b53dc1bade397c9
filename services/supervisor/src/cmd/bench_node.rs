//! `cotbus bench-node` (hidden): one endpoint process of `cotbus bench`. The source plays the
//! reasoner, the relay the interceptor (with the interceptor's own forwarding code), the sink the
//! actor. Each runs as its own process, as in the constellation; the parent starts them, reads
//! "ready" from each one's stdout, and analyses what the sink and the source write.
//!
//! Paths, interleaved message by message: `direct` (iceoryx2, source to sink), `intercepted`
//! (iceoryx2, source to relay to sink), `uds` and `tcp` (the same bytes over a Unix-domain and a
//! TCP loopback stream). Every message carries a sequence number and the FNV-1a hash of its
//! payload (iceoryx2: in the token header's `episode_id`; sockets: in the frame header), and its
//! size class, the payload length as sent (iceoryx2: in `step`), since a text-level policy may
//! change the length on the way.

use anyhow::{bail, Context, Result};
use cotbus_interceptor::service::{forward, HopPolicy};
use cotbus_interceptor::PolicySpec;
use ipc_schema::bus::{self, Bus, ConstellationId, TokenInbox, TokenOutbox};
use ipc_schema::messages::TokenHeader;
use ipc_schema::vocab::Vocab;
use ipc_schema::{monotonic_ns, Hop};
use serde::{Deserialize, Serialize};
use std::io::{BufRead, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The bench's iceoryx2 topics.
pub const TOPIC_DIRECT: &str = "bench/direct";
pub const TOPIC_RAW: &str = "bench/raw";
pub const TOPIC_DELIVERED: &str = "bench/delivered";
/// Sequence number of the end-of-run marker each path carries last.
pub const END: u64 = u64::MAX;

/// The paths of one run, in the interleaving order.
pub const PATHS: [&str; 4] = ["direct", "intercepted", "uds", "tcp"];

/// How an endpoint waits for messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum WaitMode {
    /// Sleep on the iceoryx2 event (a WaitSet), as the constellation's services do.
    Event,
    /// Poll the subscriber in a loop, yielding the core between polls.
    Spin,
}

/// Arguments of one endpoint.
#[derive(Debug, Clone, clap::Args)]
pub struct NodeArgs {
    #[arg(long, value_parser = ["source", "relay", "sink"])]
    pub role: String,
    /// Private constellation id of this run.
    #[arg(long)]
    pub id: String,
    #[arg(long, value_enum, default_value = "event")]
    pub wait: WaitMode,
    /// Relay: the interceptor policy.
    #[arg(long, default_value = "passthrough")]
    pub policy: String,
    /// Source: payload sizes in tokens, in order.
    #[arg(long, value_delimiter = ',', default_value = "16")]
    pub payloads: Vec<usize>,
    /// Source: messages per path and payload (one entry per payload).
    #[arg(long, value_delimiter = ',', default_value = "100")]
    pub samples: Vec<usize>,
    /// Source: fixed interval between two sends, microseconds (one entry per payload).
    #[arg(long, value_delimiter = ',', default_value = "200")]
    pub period_us: Vec<u64>,
    /// Largest payload, tokens (sizes the shared-memory loans).
    #[arg(long, default_value_t = 65536)]
    pub max_tokens: usize,
    #[arg(long)]
    pub uds: std::path::PathBuf,
    #[arg(long)]
    pub tcp_port: u16,
    /// Where the source or the sink writes its record.
    #[arg(long)]
    pub out: Option<std::path::PathBuf>,
}

/// What the sink saw of one message.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct Arrival {
    pub path: u8,
    pub payload_tokens: u32,
    pub sequence: u64,
    /// Source send (after the payload is in place), relay receive and send, sink receive.
    pub sent_ns: u64,
    pub relay_recv_ns: u64,
    pub relay_sent_ns: u64,
    pub recv_ns: u64,
    /// The payload hashes to what the source sent.
    pub intact: bool,
}

/// What the source sent: per (path, payload) message counts.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Sent {
    pub counts: Vec<(u8, u32, u64)>,
}

/// FNV-1a over the token ids.
pub fn fnv1a(ids: &[u32]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for id in ids {
        for b in id.to_le_bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h
}

/// A realistic payload: an oracle-style CoT's ids repeated to `n` tokens, the sequence number
/// mixed into the first id so that consecutive messages differ.
pub fn payload(base: &[u32], n: usize, sequence: u64, vocab_size: u32) -> Vec<u32> {
    let mut v: Vec<u32> = base.iter().copied().cycle().take(n).collect();
    if let Some(first) = v.first_mut() {
        *first = ((*first as u64 + sequence) % vocab_size as u64) as u32;
    }
    v
}

/// The token ids the synthetic CoTs are made of.
pub fn base_cot(vocab: &Vocab) -> Result<Vec<u32>> {
    let text = "The ketchup (left) is on the table. The target basket (right) is accessible. Other objects \
                include a milk (front), a tomato sauce (back-left), a butter (center). The immediate goal is \
                to acquire the ketchup.";
    Ok(vocab.encode(text)?)
}

// Socket frames: sequence, hash, send time (u64 each), then the payload length (u32) and the ids.
const FRAME_HEADER: usize = 8 * 3 + 4;

fn write_frame(w: &mut impl Write, buf: &mut Vec<u8>, sequence: u64, ids: &[u32]) -> std::io::Result<()> {
    buf.clear();
    buf.extend_from_slice(&sequence.to_le_bytes());
    buf.extend_from_slice(&fnv1a(ids).to_le_bytes());
    buf.extend_from_slice(&0u64.to_le_bytes());
    buf.extend_from_slice(&(ids.len() as u32).to_le_bytes());
    for id in ids {
        buf.extend_from_slice(&id.to_le_bytes());
    }
    // The send stamp goes in last, once the bytes are ready, as the iceoryx2 path stamps after
    // the payload is in shared memory.
    buf[16..24].copy_from_slice(&monotonic_ns().to_le_bytes());
    w.write_all(buf)
}

fn read_frame(r: &mut impl Read, buf: &mut Vec<u8>, path: u8) -> std::io::Result<Arrival> {
    let mut head = [0u8; FRAME_HEADER];
    r.read_exact(&mut head)?;
    let u64_at = |i: usize| u64::from_le_bytes(head[i..i + 8].try_into().expect("8 bytes"));
    let len = u32::from_le_bytes(head[24..28].try_into().expect("4 bytes")) as usize;
    buf.resize(len * 4, 0);
    r.read_exact(buf)?;
    let recv_ns = monotonic_ns();
    let ids: Vec<u32> = buf.chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes"))).collect();
    Ok(Arrival {
        path,
        payload_tokens: len as u32,
        sequence: u64_at(0),
        sent_ns: u64_at(16),
        relay_recv_ns: 0,
        relay_sent_ns: 0,
        recv_ns,
        intact: fnv1a(&ids) == u64_at(8),
    })
}

fn ready() {
    println!("ready");
    let _ = std::io::stdout().flush();
}

fn path_index(name: &str) -> u8 {
    PATHS.iter().position(|p| *p == name).expect("known path") as u8
}

/// Runs one endpoint until its part of the run is done.
pub fn run(args: &NodeArgs) -> Result<()> {
    let id = ConstellationId::new(&args.id)?;
    match args.role.as_str() {
        "sink" => sink(args, &id),
        "relay" => relay(args, &id),
        "source" => source(args, &id),
        other => bail!("unknown bench role {other:?}"),
    }
}

/// Waits for the next message on `inboxes` (event or spin), then drains them all into `take`.
/// Returns false after `idle` with nothing.
fn wait_any(
    mode: WaitMode,
    waitset: &iceoryx2::waitset::WaitSet<bus::Svc>,
    inboxes: &[&TokenInbox],
    idle: Duration,
    mut take: impl FnMut(usize, &TokenHeader, &[u32], u64),
) -> Result<bool> {
    let deadline = Instant::now() + idle;
    loop {
        let mut got = false;
        for (k, inbox) in inboxes.iter().enumerate() {
            while let Some(()) = inbox.try_recv_with(|h, ids| {
                let now = monotonic_ns();
                take(k, h, ids, now);
            })? {
                got = true;
            }
        }
        if got {
            return Ok(true);
        }
        if Instant::now() > deadline {
            return Ok(false);
        }
        match mode {
            WaitMode::Event => {
                bus::wait(waitset, Duration::from_millis(100))?;
            }
            WaitMode::Spin => std::thread::yield_now(),
        }
    }
}

fn sink(args: &NodeArgs, id: &ConstellationId) -> Result<()> {
    let bus = Bus::open(id, "bench-sink")?;
    let direct = bus.token_inbox(TOPIC_DIRECT)?;
    let delivered = bus.token_inbox(TOPIC_DELIVERED)?;
    let waitset = bus::new_waitset()?;
    let _g1 = bus::attach(&waitset, direct.listener())?;
    let _g2 = bus::attach(&waitset, delivered.listener())?;
    let _ = std::fs::remove_file(&args.uds);
    let uds = UnixListener::bind(&args.uds).with_context(|| format!("binding {}", args.uds.display()))?;
    let tcp =
        TcpListener::bind(("127.0.0.1", args.tcp_port)).with_context(|| format!("binding port {}", args.tcp_port))?;
    let arrivals: Arc<Mutex<Vec<Arrival>>> = Arc::new(Mutex::new(Vec::new()));
    // The sockets block in read(2) on their own threads in both modes: spinning on a socket is
    // not what its users do, and on two cores it would take the core the iceoryx2 sink polls on.
    let socket_thread = |mut stream: Box<dyn Read + Send>, path: u8| {
        let arrivals = arrivals.clone();
        std::thread::spawn(move || -> Result<()> {
            let mut buf = Vec::new();
            loop {
                let a = read_frame(&mut stream, &mut buf, path)?;
                let end = a.sequence == END;
                arrivals.lock().expect("arrivals lock").push(a);
                if end {
                    return Ok(());
                }
            }
        })
    };
    ready();
    let (u, _) = uds.accept()?;
    let (t, _) = tcp.accept()?;
    t.set_nodelay(true)?;
    let threads = [socket_thread(Box::new(u), path_index("uds")), socket_thread(Box::new(t), path_index("tcp"))];
    let mut ended = [false; 2];
    let mut local = Vec::new();
    while !(ended[0] && ended[1]) {
        let alive =
            wait_any(args.wait, &waitset, &[&direct, &delivered], Duration::from_secs(20), |k, h, ids, now| {
                let intercepted = k == 1;
                let hops = &h.stamp.hops;
                let (sent, relay_recv, relay_sent) = if intercepted {
                    (
                        hops[Hop::CotRaw as usize].send_ns,
                        hops[Hop::CotRaw as usize].recv_ns,
                        hops[Hop::CotDelivered as usize].send_ns,
                    )
                } else {
                    (hops[Hop::CotDelivered as usize].send_ns, 0, 0)
                };
                if h.sequence == END {
                    ended[k] = true;
                }
                local.push(Arrival {
                    path: if intercepted { path_index("intercepted") } else { path_index("direct") },
                    payload_tokens: h.step,
                    sequence: h.sequence,
                    sent_ns: sent,
                    relay_recv_ns: relay_recv,
                    relay_sent_ns: relay_sent,
                    recv_ns: now,
                    intact: fnv1a(ids) == h.episode_id,
                });
            })?;
        if !alive {
            bail!("sink: nothing arrived for 20 s (direct ended {}, intercepted ended {})", ended[0], ended[1]);
        }
    }
    for t in threads {
        t.join().map_err(|_| anyhow::anyhow!("socket reader panicked"))??;
    }
    let mut all = local;
    all.extend(arrivals.lock().expect("arrivals lock").drain(..));
    let out = args.out.as_ref().context("sink needs --out")?;
    std::fs::write(out, serde_json::to_vec(&all)?).with_context(|| format!("writing {}", out.display()))?;
    let _ = std::fs::remove_file(&args.uds);
    Ok(())
}

fn relay(args: &NodeArgs, id: &ConstellationId) -> Result<()> {
    let vocab = Vocab::load_default()?;
    let spec = PolicySpec::parse(&args.policy)?;
    let mut policy = HopPolicy::new(&spec)?;
    let bus = Bus::open(id, "bench-relay")?;
    let raw = bus.token_inbox(TOPIC_RAW)?;
    // A text-level policy may lengthen a message (entity names differ in length): leave room, or
    // the hop refuses the longer message and the sink counts it lost.
    let out = bus.token_outbox(TOPIC_DELIVERED, args.max_tokens * 2 + 64)?;
    let waitset = bus::new_waitset()?;
    let _g = bus::attach(&waitset, raw.listener())?;
    ready();
    let deadline = Duration::from_secs(20);
    let mut last = Instant::now();
    loop {
        let mut ended = false;
        while let Some(()) = raw.try_recv_with(|h, ids| {
            ended |= h.sequence == END;
            forward(&mut policy, &vocab, *h, ids, Hop::CotRaw, Hop::CotDelivered, &out);
        })? {
            last = Instant::now();
        }
        if ended {
            return Ok(());
        }
        if last.elapsed() > deadline {
            bail!("relay: nothing arrived for 20 s");
        }
        match args.wait {
            WaitMode::Event => {
                bus::wait(&waitset, Duration::from_millis(100))?;
            }
            WaitMode::Spin => std::thread::yield_now(),
        }
    }
}

fn source(args: &NodeArgs, id: &ConstellationId) -> Result<()> {
    if args.samples.len() != args.payloads.len() || args.period_us.len() != args.payloads.len() {
        bail!("source: --samples and --period-us need one entry per payload");
    }
    let vocab = Vocab::load_default()?;
    let base = base_cot(&vocab)?;
    let bus = Bus::open(id, "bench-source")?;
    let direct: TokenOutbox = bus.token_outbox(TOPIC_DIRECT, args.max_tokens)?;
    let raw: TokenOutbox = bus.token_outbox(TOPIC_RAW, args.max_tokens)?;
    let mut uds = UnixStream::connect(&args.uds).with_context(|| format!("connecting {}", args.uds.display()))?;
    let mut tcp = TcpStream::connect(("127.0.0.1", args.tcp_port))?;
    tcp.set_nodelay(true)?;
    ready();
    // Wait for the parent's go (a line on stdin), so every endpoint is up before the first send.
    let mut line = String::new();
    std::io::stdin().lock().read_line(&mut line)?;
    let mut sent = Sent::default();
    let mut frame = Vec::new();
    let send_iox = |out: &TokenOutbox, hop: Hop, seq: u64, ids: &[u32]| -> Result<()> {
        let header =
            TokenHeader { sequence: seq, episode_id: fnv1a(ids), step: ids.len() as u32, ..TokenHeader::default() };
        out.send_marked(header, ids, |h| h.stamp.mark_send(hop))?;
        Ok(())
    };
    let mut seq = 0u64;
    for (k, &n) in args.payloads.iter().enumerate() {
        let period = Duration::from_micros(args.period_us[k]);
        // Fixed-rate sending: the schedule is kept whatever the receivers do, so a stalled hop
        // shows as latency (and the parent corrects the histograms for the interval).
        let mut next = Instant::now();
        for _ in 0..args.samples[k] {
            for (p, name) in PATHS.iter().enumerate() {
                seq += 1;
                let ids = payload(&base, n, seq, vocab.size());
                let now = Instant::now();
                if next > now {
                    std::thread::sleep(next - now);
                }
                next += period;
                match *name {
                    "direct" => send_iox(&direct, Hop::CotDelivered, seq, &ids)?,
                    "intercepted" => send_iox(&raw, Hop::CotRaw, seq, &ids)?,
                    "uds" => write_frame(&mut uds, &mut frame, seq, &ids)?,
                    _ => write_frame(&mut tcp, &mut frame, seq, &ids)?,
                }
                match sent.counts.iter_mut().find(|c| c.0 == p as u8 && c.1 == n as u32) {
                    Some(c) => c.2 += 1,
                    None => sent.counts.push((p as u8, n as u32, 1)),
                }
            }
        }
    }
    let end = [0u32];
    send_iox(&direct, Hop::CotDelivered, END, &end)?;
    send_iox(&raw, Hop::CotRaw, END, &end)?;
    write_frame(&mut uds, &mut frame, END, &end)?;
    write_frame(&mut tcp, &mut frame, END, &end)?;
    let out = args.out.as_ref().context("source needs --out")?;
    std::fs::write(out, serde_json::to_vec(&sent)?).with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_a_flipped_bit_is_caught() {
        let ids: Vec<u32> = (0..300).map(|i| i * 7 % 545).collect();
        let mut buf = Vec::new();
        let mut wire = Vec::new();
        write_frame(&mut wire, &mut buf, 42, &ids).unwrap();
        let a = read_frame(&mut wire.as_slice(), &mut Vec::new(), 2).unwrap();
        assert_eq!((a.sequence, a.payload_tokens, a.intact, a.path), (42, 300, true, 2));
        assert!(a.recv_ns >= a.sent_ns);
        let last = wire.len() - 1;
        wire[last] ^= 1;
        assert!(!read_frame(&mut wire.as_slice(), &mut Vec::new(), 2).unwrap().intact);
    }

    #[test]
    fn payloads_have_the_asked_length_and_differ_by_sequence() {
        let base = [5u32, 6, 7];
        let a = payload(&base, 10, 1, 545);
        let b = payload(&base, 10, 2, 545);
        assert_eq!(a.len(), 10);
        assert_eq!(&a[1..], &b[1..]);
        assert_ne!(fnv1a(&a), fnv1a(&b));
        assert_eq!(payload(&base, 0, 3, 545), Vec::<u32>::new());
    }
}
