//! `cotbus bench-node` (hidden): one endpoint process of `cotbus bench`. The source plays the
//! reasoner, the relay the interceptor (with the interceptor's own forwarding code), the sink the
//! actor. Each runs as its own process, as in the constellation; the parent starts them, reads
//! "ready" from each one's stdout, and analyses what the sink and the source write.
//!
//! Paths, interleaved message by message: `direct` (iceoryx2, source to sink), `intercepted`
//! (iceoryx2, source to relay to sink), `signed` (the intercepted path with the source signing
//! each message before its send stamp and the sink verifying it before its receive stamp, as the
//! reasoner and the actor's signature guard do), `uds` and `tcp` (the same bytes over a
//! Unix-domain and a TCP loopback stream), and `uds-relay` (Unix-domain streams from the source
//! to the relay and on to the sink: the same topology as `intercepted`, so what a relay adds
//! is compared with a relay, both sleeping in the kernel between messages). Every message carries a sequence number and the FNV-1a hash of its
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
pub const TOPIC_SIGNED_RAW: &str = "bench/signed-raw";
pub const TOPIC_SIGNED_DELIVERED: &str = "bench/signed-delivered";
/// Subscriber queue depth of the bench's topics: four times iceoryx2's default of 16, so a
/// receiver descheduled for tens of milliseconds on a busy machine is late, not lossy (the
/// publisher overwrites the oldest sample of a full queue).
pub const BENCH_QUEUE_DEPTH: usize = 64;
/// Sequence number of the end-of-run marker each path carries last.
pub const END: u64 = u64::MAX;

/// The paths of one run, in the interleaving order.
pub const PATHS: [&str; 6] = ["direct", "intercepted", "signed", "uds", "tcp", "uds-relay"];

/// The socket the relay listens on for the source's `uds-relay` stream.
fn relay_socket(uds: &std::path::Path) -> std::path::PathBuf {
    uds.with_extension("relay")
}

/// The socket the sink listens on for the relay's `uds-relay` stream.
fn relayed_socket(uds: &std::path::Path) -> std::path::PathBuf {
    uds.with_extension("relayed")
}

/// The key of the `signed` path. A fixed one: the bench measures what the tag costs, and its
/// endpoints are not a constellation's.
fn bench_key() -> ipc_schema::sign::SigningKey {
    ipc_schema::sign::SigningKey::from_bytes([0x5a; ipc_schema::sign::KEY_LEN])
}

pub use crate::bench::WaitMode;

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
    /// Pin this process to this CPU (sched_setaffinity), so the scheduler cannot move it.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Sink: pin its socket reader threads to this CPU (not the one its iceoryx2 loop spins on).
    #[arg(long)]
    pub socket_cpu: Option<usize>,
    /// Another bench process runs on this CPU: in spin mode, yield between polls.
    #[arg(long)]
    pub share_core: bool,
    /// Depth of the iceoryx2 subscriber queues (all three nodes must agree).
    #[arg(long, default_value_t = BENCH_QUEUE_DEPTH)]
    pub queue_depth: usize,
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

/// What the relay spent: CPU time (user and system) of its iceoryx2 loop and of its socket
/// relay thread, each over the messages it forwarded (end markers included), from its ready to
/// its last message.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct RelayCpu {
    pub iceoryx2_cpu_ns: u64,
    pub iceoryx2_messages: u64,
    pub uds_cpu_ns: u64,
    pub uds_messages: u64,
}

/// The CPU time the calling thread has used (CLOCK_THREAD_CPUTIME_ID: user and system).
fn thread_cpu_ns() -> u64 {
    let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `t` is a valid timespec for the call to fill.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

/// What the source sent: per (path, payload) message counts.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Sent {
    pub counts: Vec<(u8, u32, u64)>,
}

/// FNV-1a over the token ids, a word at a time (a quarter of the byte-wise cost: the source
/// hashes every message before sending it, the receivers after).
pub fn fnv1a(ids: &[u32]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &id in ids {
        h ^= id as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// A realistic payload: an oracle-style CoT's ids repeated to `n` tokens, the sequence number
/// mixed into the first id so that consecutive messages differ.
pub fn payload(base: &[u32], n: usize, sequence: u64, vocab_size: u32) -> Vec<u32> {
    let mut v: Vec<u32> = base.iter().copied().cycle().take(n).collect();
    mark_sequence(&mut v, base, sequence, vocab_size);
    v
}

/// Mixes `sequence` into the first id of a payload built from `base`.
fn mark_sequence(ids: &mut [u32], base: &[u32], sequence: u64, vocab_size: u32) {
    if let (Some(first), Some(&b)) = (ids.first_mut(), base.first()) {
        *first = ((b as u64 + sequence) % vocab_size as u64) as u32;
    }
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

fn write_frame(w: &mut impl Write, buf: &mut Vec<u8>, sequence: u64, hash: u64, ids: &[u32]) -> std::io::Result<()> {
    buf.clear();
    buf.extend_from_slice(&sequence.to_le_bytes());
    buf.extend_from_slice(&hash.to_le_bytes());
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
    if let Some(cpu) = args.cpu {
        pin_to(cpu)?;
    }
    match args.role.as_str() {
        "sink" => sink(args, &id),
        "relay" => relay(args, &id),
        "source" => source(args, &id),
        other => bail!("unknown bench role {other:?}"),
    }
}

fn sleep_until(t: Instant) {
    let now = Instant::now();
    if t > now {
        std::thread::sleep(t - now);
    }
}

/// Pins the calling thread (and the threads it starts later) to one CPU.
fn pin_to(cpu: usize) -> Result<()> {
    let mut set = nix::sched::CpuSet::new();
    set.set(cpu).with_context(|| format!("CPU {cpu} is out of range"))?;
    nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set)
        .with_context(|| format!("pinning to CPU {cpu}"))?;
    Ok(())
}

/// One idle turn of a receive loop: sleep on the event, or spin (yielding when the core is shared).
fn idle_turn(args: &NodeArgs, waitset: &iceoryx2::waitset::WaitSet<bus::Svc>) -> Result<()> {
    match args.wait {
        WaitMode::Event => {
            bus::wait(waitset, Duration::from_millis(100))?;
        }
        WaitMode::Spin if args.share_core => std::thread::yield_now(),
        WaitMode::Spin => std::hint::spin_loop(),
    }
    Ok(())
}

/// Waits for the next message on `inboxes` (event or spin), then drains them all into `take`.
/// Returns false after `idle` with nothing.
fn wait_any(
    args: &NodeArgs,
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
        idle_turn(args, waitset)?;
    }
}

fn sink(args: &NodeArgs, id: &ConstellationId) -> Result<()> {
    let bus = Bus::open(id, "bench-sink")?.with_slice_buffer(args.queue_depth);
    let direct = bus.token_inbox(TOPIC_DIRECT)?;
    let delivered = bus.token_inbox(TOPIC_DELIVERED)?;
    let signed = bus.token_inbox(TOPIC_SIGNED_DELIVERED)?;
    let waitset = bus::new_waitset()?;
    let _g1 = bus::attach(&waitset, direct.listener())?;
    let _g2 = bus::attach(&waitset, delivered.listener())?;
    let _g3 = bus::attach(&waitset, signed.listener())?;
    let key = bench_key();
    let _ = std::fs::remove_file(&args.uds);
    let uds = UnixListener::bind(&args.uds).with_context(|| format!("binding {}", args.uds.display()))?;
    let tcp =
        TcpListener::bind(("127.0.0.1", args.tcp_port)).with_context(|| format!("binding port {}", args.tcp_port))?;
    let relayed_path = relayed_socket(&args.uds);
    let _ = std::fs::remove_file(&relayed_path);
    let relayed = UnixListener::bind(&relayed_path).with_context(|| format!("binding {}", relayed_path.display()))?;
    let arrivals: Arc<Mutex<Vec<Arrival>>> = Arc::new(Mutex::new(Vec::new()));
    // The sockets block in read(2) on their own threads in both modes: spinning on a socket is
    // not what its users do, and on two cores it would take the core the iceoryx2 sink polls on.
    // For the same reason they run on `--socket-cpu` when given: a reader woken on the core the
    // sink spins on would wait for the sink's time slice to end.
    let socket_thread = |mut stream: Box<dyn Read + Send>, path: u8| {
        let arrivals = arrivals.clone();
        let cpu = args.socket_cpu;
        std::thread::spawn(move || -> Result<()> {
            if let Some(c) = cpu {
                pin_to(c)?;
            }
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
    let (r, _) = relayed.accept()?;
    let threads = [
        socket_thread(Box::new(u), path_index("uds")),
        socket_thread(Box::new(t), path_index("tcp")),
        socket_thread(Box::new(r), path_index("uds-relay")),
    ];
    let mut ended = [false; 3];
    let mut local = Vec::new();
    let paths = [path_index("direct"), path_index("intercepted"), path_index("signed")];
    while !ended.iter().all(|&e| e) {
        let inboxes = [&direct, &delivered, &signed];
        let alive = wait_any(args, &waitset, &inboxes, Duration::from_secs(20), |k, h, ids, now| {
            let intercepted = k > 0;
            // The signed path's message is received once its tag is checked.
            let (now, authentic) = if k == 2 {
                let valid = key.verify_cot(h, ids, h.episode_id, h.step);
                (monotonic_ns(), valid)
            } else {
                (now, true)
            };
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
                path: paths[k],
                payload_tokens: h.step,
                sequence: h.sequence,
                sent_ns: sent,
                relay_recv_ns: relay_recv,
                relay_sent_ns: relay_sent,
                recv_ns: now,
                intact: authentic && fnv1a(ids) == h.episode_id,
            });
        })?;
        if !alive {
            bail!("sink: nothing arrived for 20 s (direct, intercepted, signed ended: {ended:?})");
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
    let _ = std::fs::remove_file(&relayed_path);
    Ok(())
}

/// The relay's `uds-relay` hop: takes the source's stream and forwards each frame as it came,
/// blocking in read(2) between frames (the socket counterpart of a sleeping relay). Ends after
/// the end marker.
fn relay_stream(args: &NodeArgs) -> Result<std::thread::JoinHandle<Result<(u64, u64)>>> {
    let listen = relay_socket(&args.uds);
    let _ = std::fs::remove_file(&listen);
    let listener = UnixListener::bind(&listen).with_context(|| format!("binding {}", listen.display()))?;
    let relayed = relayed_socket(&args.uds);
    let mut onward = UnixStream::connect(&relayed).with_context(|| format!("connecting {}", relayed.display()))?;
    Ok(std::thread::spawn(move || -> Result<(u64, u64)> {
        let (mut from, _) = listener.accept()?;
        let mut frame = Vec::new();
        let (cpu0, mut messages) = (thread_cpu_ns(), 0u64);
        loop {
            let mut head = [0u8; FRAME_HEADER];
            from.read_exact(&mut head)?;
            let len = u32::from_le_bytes(head[24..28].try_into().expect("4 bytes")) as usize;
            frame.clear();
            frame.extend_from_slice(&head);
            frame.resize(FRAME_HEADER + len * 4, 0);
            from.read_exact(&mut frame[FRAME_HEADER..])?;
            onward.write_all(&frame)?;
            messages += 1;
            if u64::from_le_bytes(head[0..8].try_into().expect("8 bytes")) == END {
                let _ = std::fs::remove_file(&listen);
                return Ok((thread_cpu_ns() - cpu0, messages));
            }
        }
    }))
}

fn relay(args: &NodeArgs, id: &ConstellationId) -> Result<()> {
    let vocab = Vocab::load_default()?;
    let spec = PolicySpec::parse(&args.policy)?;
    // A text-level policy may lengthen a message (entity names differ in length): leave room, or
    // the hop forwards the clean message as a policy failure.
    let max_out = args.max_tokens * 2 + 64;
    let mut policy = HopPolicy::new(&spec, 1, max_out)?;
    let bus = Bus::open(id, "bench-relay")?.with_slice_buffer(args.queue_depth);
    let raw = bus.token_inbox(TOPIC_RAW)?;
    let out = bus.token_outbox(TOPIC_DELIVERED, max_out)?;
    let signed_raw = bus.token_inbox(TOPIC_SIGNED_RAW)?;
    let signed_out = bus.token_outbox(TOPIC_SIGNED_DELIVERED, max_out)?;
    let waitset = bus::new_waitset()?;
    let _g1 = bus::attach(&waitset, raw.listener())?;
    let _g2 = bus::attach(&waitset, signed_raw.listener())?;
    let stream = relay_stream(args)?;
    ready();
    let deadline = Duration::from_secs(20);
    let mut last = Instant::now();
    let mut ended = [false; 2];
    let (cpu0, mut messages) = (thread_cpu_ns(), 0u64);
    loop {
        for (k, (inbox, out)) in [(&raw, &out), (&signed_raw, &signed_out)].into_iter().enumerate() {
            while let Some(()) = inbox.try_recv_with(|h, ids| {
                ended[k] |= h.sequence == END;
                forward(&mut policy, &vocab, *h, ids, Hop::CotRaw, Hop::CotDelivered, out);
            })? {
                last = Instant::now();
                messages += 1;
            }
        }
        if ended.iter().all(|&e| e) {
            let iceoryx2_cpu_ns = thread_cpu_ns() - cpu0;
            let (uds_cpu_ns, uds_messages) =
                stream.join().map_err(|_| anyhow::anyhow!("the uds-relay thread panicked"))??;
            let cpu = RelayCpu { iceoryx2_cpu_ns, iceoryx2_messages: messages, uds_cpu_ns, uds_messages };
            let out = args.out.as_ref().context("relay needs --out")?;
            std::fs::write(out, serde_json::to_vec(&cpu)?).with_context(|| format!("writing {}", out.display()))?;
            return Ok(());
        }
        if last.elapsed() > deadline {
            bail!("relay: nothing arrived for 20 s");
        }
        idle_turn(args, &waitset)?;
    }
}

fn source(args: &NodeArgs, id: &ConstellationId) -> Result<()> {
    if args.samples.len() != args.payloads.len() || args.period_us.len() != args.payloads.len() {
        bail!("source: --samples and --period-us need one entry per payload");
    }
    let vocab = Vocab::load_default()?;
    let base = base_cot(&vocab)?;
    let bus = Bus::open(id, "bench-source")?.with_slice_buffer(args.queue_depth);
    let direct: TokenOutbox = bus.token_outbox(TOPIC_DIRECT, args.max_tokens)?;
    let raw: TokenOutbox = bus.token_outbox(TOPIC_RAW, args.max_tokens)?;
    let signed_raw: TokenOutbox = bus.token_outbox(TOPIC_SIGNED_RAW, args.max_tokens)?;
    let key = bench_key();
    let mut uds = UnixStream::connect(&args.uds).with_context(|| format!("connecting {}", args.uds.display()))?;
    let mut tcp = TcpStream::connect(("127.0.0.1", args.tcp_port))?;
    tcp.set_nodelay(true)?;
    let relay_path = relay_socket(&args.uds);
    let mut uds_relay =
        UnixStream::connect(&relay_path).with_context(|| format!("connecting {}", relay_path.display()))?;
    ready();
    // Wait for the parent's go (a line on stdin), so every endpoint is up before the first send.
    let mut line = String::new();
    std::io::stdin().lock().read_line(&mut line)?;
    let mut sent = Sent::default();
    let mut frame = Vec::new();
    let send_iox = |out: &TokenOutbox, hop: Hop, seq: u64, hash: u64, ids: &[u32]| -> Result<()> {
        let header = TokenHeader { sequence: seq, episode_id: hash, step: ids.len() as u32, ..TokenHeader::default() };
        out.send_marked(header, ids, |h| h.stamp.mark_send(hop))?;
        Ok(())
    };
    // Signed: the send stamp is moved back by the time the tag took, so the path's latency holds
    // it and is otherwise stamped where the intercepted path's is (after the copy into the loan).
    let send_signed = |seq: u64, hash: u64, ids: &[u32]| -> Result<()> {
        let mut header =
            TokenHeader { sequence: seq, episode_id: hash, step: ids.len() as u32, ..TokenHeader::default() };
        let t0 = monotonic_ns();
        key.sign_cot(&mut header, ids);
        let signing = monotonic_ns() - t0;
        signed_raw.send_marked(header, ids, |h| {
            h.stamp.mark_send(Hop::CotRaw);
            h.stamp.hops[Hop::CotRaw as usize].send_ns -= signing;
        })?;
        Ok(())
    };
    let mut seq = 0u64;
    for (k, &n) in args.payloads.iter().enumerate() {
        let period = Duration::from_micros(args.period_us[k]);
        // Fixed-rate sending: the schedule is kept whatever the receivers do, so a stalled hop
        // shows as latency (and the parent corrects the histograms for the interval). The next
        // message is prepared (built and hashed: 0.1-0.5 ms at 65,536 tokens) just before its
        // send time, not right after a send: on a core shared with the relay, preparing right
        // after a send would hold the core the relay needs to take that message.
        // The lead is kept under half the period, so one preparation slowed by preemption
        // cannot leave the source preparing straight after every later send.
        let max_lead = period / 2;
        let mut lead = Duration::from_micros(50).min(max_lead);
        let mut next = Instant::now() + period;
        let mut ids = payload(&base, n, 0, vocab.size());
        for _ in 0..args.samples[k] {
            for (p, name) in PATHS.iter().enumerate() {
                seq += 1;
                sleep_until(next.checked_sub(lead).unwrap_or(next));
                let prepared = Instant::now();
                mark_sequence(&mut ids, &base, seq, vocab.size());
                let hash = fnv1a(&ids);
                lead = lead.max(prepared.elapsed() * 2 + Duration::from_micros(50)).min(max_lead);
                sleep_until(next);
                next += period;
                match *name {
                    "direct" => send_iox(&direct, Hop::CotDelivered, seq, hash, &ids)?,
                    "intercepted" => send_iox(&raw, Hop::CotRaw, seq, hash, &ids)?,
                    "signed" => send_signed(seq, hash, &ids)?,
                    "uds" => write_frame(&mut uds, &mut frame, seq, hash, &ids)?,
                    "uds-relay" => write_frame(&mut uds_relay, &mut frame, seq, hash, &ids)?,
                    _ => write_frame(&mut tcp, &mut frame, seq, hash, &ids)?,
                }
                match sent.counts.iter_mut().find(|c| c.0 == p as u8 && c.1 == n as u32) {
                    Some(c) => c.2 += 1,
                    None => sent.counts.push((p as u8, n as u32, 1)),
                }
            }
        }
    }
    let end = [0u32];
    send_iox(&direct, Hop::CotDelivered, END, fnv1a(&end), &end)?;
    send_iox(&raw, Hop::CotRaw, END, fnv1a(&end), &end)?;
    send_signed(END, fnv1a(&end), &end)?;
    write_frame(&mut uds, &mut frame, END, fnv1a(&end), &end)?;
    write_frame(&mut tcp, &mut frame, END, fnv1a(&end), &end)?;
    write_frame(&mut uds_relay, &mut frame, END, fnv1a(&end), &end)?;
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
        write_frame(&mut wire, &mut buf, 42, fnv1a(&ids), &ids).unwrap();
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
