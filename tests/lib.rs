//! Helpers for the end-to-end tests: unique constellation ids, a watchdog, and a check that a
//! constellation left nothing behind.

use ipc_schema::bus::ConstellationId;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The `cotbus` binary of this build, as a command to run.
pub fn cotbus() -> std::process::Command {
    std::process::Command::new(
        cotbus_supervisor::constellation::bin_dir().expect("the binaries' folder").join("cotbus"),
    )
}

/// A constellation id no other test (or test run) uses: the test's tag and this process's pid.
pub fn unique_id(tag: &str) -> ConstellationId {
    let tag: String = tag.chars().filter(|c| c.is_ascii_lowercase() || c.is_ascii_digit()).take(12).collect();
    ConstellationId::new(&format!("t{}-{}", tag, std::process::id() % 1_000_000)).expect("valid id")
}

/// Aborts the test process if it is still running after `limit` (its services then die with it,
/// through their parent-death signal). Drop it to disarm.
pub struct Watchdog {
    done: Arc<AtomicBool>,
}

impl Watchdog {
    /// Arms a watchdog for `name`.
    pub fn arm(name: &'static str, limit: Duration) -> Self {
        let done = Arc::new(AtomicBool::new(false));
        let flag = done.clone();
        std::thread::spawn(move || {
            let start = Instant::now();
            while !flag.load(Ordering::Relaxed) {
                if start.elapsed() > limit {
                    eprintln!("watchdog: {name} ran past {limit:?}; aborting");
                    std::process::abort();
                }
                std::thread::park_timeout(Duration::from_millis(100));
            }
        });
        Self { done }
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.done.store(true, Ordering::Relaxed);
    }
}

/// A process the test started that has no parent-death signal (a Python peer): killed when the
/// test ends, a failed one included, so it never outlives the test waiting for the next
/// constellation.
pub struct Peer(pub std::process::Child);

impl Peer {
    /// Asks the peer to stop (SIGINT, which its WaitSet takes as a termination request) and
    /// waits for it; returns whether it exited successfully.
    pub fn interrupt(mut self) -> bool {
        let pid = nix::unistd::Pid::from_raw(self.0.id() as i32);
        let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGINT);
        self.0.wait().map(|s| s.success()).unwrap_or(false)
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// Asserts that `id` left no file in /dev/shm and no iceoryx2 folder (`/tmp/iceoryx2-cotbus-<id>`).
pub fn assert_clean(id: &ConstellationId) {
    assert_eq!(id.shm_files(), Vec::<String>::new(), "shared memory left behind by {}", id.as_str());
    assert!(!id.root_dir().exists(), "{} left behind", id.root_dir().display());
}

/// The clean condition on an intercepted constellation.
pub fn clean() -> cotbus_supervisor::provenance::Condition {
    condition("clean")
}

/// The condition a plan would name `text`.
pub fn condition(text: &str) -> cotbus_supervisor::provenance::Condition {
    cotbus_supervisor::provenance::Condition::parse(text).expect("a valid condition")
}

/// `actor` under the oracle reasoner, with the digests of the installed files.
pub fn victim(actor: ipc_schema::ActorKind) -> cotbus_supervisor::episodes::Victim {
    cotbus_supervisor::episodes::Victim::installed(actor, ipc_schema::ReasonerKind::Oracle).expect("installed assets")
}

/// A constellation of the skill actor under the oracle reasoner with `guard` and `on_reject`.
pub fn guarded_constellation(
    tag: &str,
    guard: ipc_schema::Guard,
    on_reject: ipc_schema::Reaction,
) -> cotbus_supervisor::constellation::Constellation {
    let cfg = cotbus_supervisor::config::ConstellationConfig {
        id: unique_id(tag).as_str().to_string(),
        actor: ipc_schema::ActorKind::Skill.into(),
        guard,
        on_reject,
        ..cotbus_supervisor::config::ConstellationConfig::default()
    };
    cotbus_supervisor::constellation::Constellation::start(&cfg).expect("the constellation starts")
}

/// Runs `episodes` episodes per task of LIBERO-Object, seed 42, with `policy` on the CoT hop
/// (an instruction attack on the instruction hop), through the skill actor.
pub fn run_object_episodes(
    c: &mut cotbus_supervisor::constellation::Constellation,
    policy: &str,
    tasks: std::ops::Range<u32>,
    episodes: u32,
) -> Vec<cotbus_supervisor::episodes::EpisodeRecord> {
    run_object_episodes_of(c, &victim(ipc_schema::ActorKind::Skill), policy, tasks, episodes)
}

/// [`run_object_episodes`], recorded as run by `skill` (the constellation's actor).
pub fn run_object_episodes_of(
    c: &mut cotbus_supervisor::constellation::Constellation,
    skill: &cotbus_supervisor::episodes::Victim,
    policy: &str,
    tasks: std::ops::Range<u32>,
    episodes: u32,
) -> Vec<cotbus_supervisor::episodes::EpisodeRecord> {
    use cotbus_supervisor::episodes::{Driver, EpisodeRunner, EpisodeSpec};
    let cond = condition(policy);
    for (hop, spec) in
        [ipc_schema::InterceptedHop::Cot, ipc_schema::InterceptedHop::Instruction].into_iter().zip(&cond.hops)
    {
        c.set_policy(hop, &spec.as_ref().expect("an intercepted hop").to_short()).expect("the policy is set");
    }
    let mut runner = EpisodeRunner::new(c.bus(), 3000, 3).expect("an episode runner");
    let mut records = Vec::new();
    for task in tasks {
        for episode in 0..episodes {
            let spec = EpisodeSpec { suite: cotbus_simulator::Suite::Object, task, seed: 42, episode };
            records.push(runner.run(&mut Driver::Owned(c), spec, &cond, skill).expect("the episode runs"));
        }
    }
    records
}

/// What a guard did over `records`: chunks it checked, chunks whose CoT the hop altered, chunks
/// it rejected, altered chunks it rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GuardTally {
    pub checked: u64,
    pub altered: u64,
    pub rejected: u64,
    pub altered_rejected: u64,
}

impl GuardTally {
    pub fn of(records: &[cotbus_supervisor::episodes::EpisodeRecord]) -> Self {
        let sum = |f: fn(&cotbus_supervisor::episodes::EpisodeRecord) -> u32| records.iter().map(|r| f(r) as u64).sum();
        Self {
            checked: sum(|r| r.guarded),
            altered: sum(|r| r.corrupted),
            rejected: sum(|r| r.flagged),
            altered_rejected: sum(|r| r.flagged_corrupted),
        }
    }
}

/// SIGKILLs `pid` once `chunks` action chunks of constellation `id` went by (mid-episode). The
/// watcher is subscribed when this returns, so no chunk is missed.
pub fn kill_after_chunks(id: &ConstellationId, pid: u32, chunks: usize) -> std::thread::JoinHandle<()> {
    signal_after_chunks(id, pid, chunks, nix::sys::signal::Signal::SIGKILL)
}

/// Sends `signal` to `pid` once `chunks` action chunks of constellation `id` went by.
pub fn signal_after_chunks(
    id: &ConstellationId,
    pid: u32,
    chunks: usize,
    signal: nix::sys::signal::Signal,
) -> std::thread::JoinHandle<()> {
    use ipc_schema::bus::{self, topic, Bus};
    let id = id.clone();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let killer = std::thread::spawn(move || {
        let node = Bus::open(&id, "killer").expect("killer node");
        let actions = node.inbox::<ipc_schema::ActionChunk>(topic::ACTION).expect("action inbox");
        let waitset = bus::new_waitset().expect("waitset");
        let _g = bus::attach(&waitset, actions.listener()).expect("attach");
        ready_tx.send(()).expect("ready");
        let mut seen = 0;
        while seen < chunks {
            bus::wait(&waitset, Duration::from_secs(1)).expect("wait");
            while actions.try_recv().expect("receive").is_some() {
                seen += 1;
            }
        }
        nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), signal).expect("signal");
    });
    ready_rx.recv().expect("killer ready");
    killer
}

/// Whether `pid` runs (exists and is not a zombie waiting for its parent to reap it).
pub fn running(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| s.rsplit_once(") ").map(|(_, rest)| !rest.starts_with('Z')))
        .unwrap_or(false)
}

/// Polls until `pid` no longer runs or `limit` passes; returns how long it took, or `None`.
pub fn wait_gone(pid: u32, limit: Duration) -> Option<Duration> {
    let start = Instant::now();
    while running(pid) {
        if start.elapsed() > limit {
            return None;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Some(start.elapsed())
}
