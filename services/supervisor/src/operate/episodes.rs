//! Running episodes against a constellation: attempts and re-runs, the per-episode JSON lines,
//! the success table and the per-hop latency percentiles.

use crate::constellation::{running_state, Constellation};
use crate::provenance::{check_delivery, Assets, Condition, Defense, Delivered, COTBUS_VERSION};
use anyhow::{bail, Context, Result};
use cotbus_simulator::Suite;
use hdrhistogram::Histogram;
use ipc_schema::bus::{topic, Bus, CallError, Client};
use ipc_schema::messages::{EpisodeRequest, EpisodeResponse, EpisodeStatus};
use ipc_schema::names::{Actor, ReasonerKind, WorldKind};
use ipc_schema::{read_fixed_str, Hop, HOP_COUNT};
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

/// One episode to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeSpec {
    pub suite: Suite,
    pub task: u32,
    pub seed: u64,
    pub episode: u32,
}

/// One finished episode, as appended to `episodes.jsonl`.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeRecord {
    pub suite: String,
    pub task: u32,
    pub seed: u64,
    pub episode: u32,
    /// The condition the episode ran under (its delivery checked: see `delivered`).
    pub condition: String,
    /// The world it ran in: lite or libero.
    pub world: String,
    pub actor: String,
    /// The model under test (the actor's decoder).
    pub model: String,
    /// What wrote the CoT: oracle or model.
    pub reasoner: String,
    /// [`Assets::digest`]: with the model, reasoner and condition, what tells episodes apart.
    pub assets_digest: String,
    /// The actor's guard and reaction ([`Defense::label`]); absent without a guard.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub defense: Option<String>,
    /// The external interceptor that ran the condition's policies (`external:NAME`); absent
    /// for cotbus-interceptor.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub interceptor: Option<String>,
    pub success: bool,
    pub steps: u32,
    pub wall_s: f64,
    /// Attempts it took (more than 1 after a crash, a timeout or a delivery mismatch).
    pub attempts: u32,
    pub pids: BTreeMap<String, u32>,
    /// Chunks whose CoT the actor's guard checked, were corrupted, were flagged, were both.
    pub guarded: u32,
    pub corrupted: u32,
    pub flagged: u32,
    pub flagged_corrupted: u32,
    /// What each hop delivered, as the delivered messages carried it.
    pub delivered: Delivered,
    pub tokenizer_sha256: String,
    /// SHA-256 of each weights file the actor and reasoner loaded.
    pub weights: BTreeMap<String, String>,
    pub cotbus_version: String,
    /// The episode's recording (`--record`), named relative to the recording folder.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recording: Option<crate::record::RecordingRef>,
    /// The attempt that counted, as the bus named it (what a recording is kept by); not written.
    #[serde(skip)]
    pub attempt_id: u64,
}

/// What runs the episodes: the actor's decoder, the reasoner, and the digests of their files.
#[derive(Debug, Clone)]
pub struct Victim {
    pub actor: Actor,
    /// The world it is evaluated in (the constellation's simulator serves it).
    pub world: WorldKind,
    pub reasoner: ReasonerKind,
    /// The name an external reasoner announced (records name the reasoner `external:NAME`).
    pub reasoner_peer: Option<String>,
    pub assets: Assets,
    pub defense: Defense,
}

impl Victim {
    /// `actor` under `reasoner` without a guard, with the digests of the installed files they load.
    pub fn installed(actor: impl Into<Actor>, reasoner: ReasonerKind) -> Result<Self> {
        let actor = actor.into();
        let assets = Assets::installed(&actor, reasoner)?;
        Ok(Self { actor, world: WorldKind::Lite, reasoner, reasoner_peer: None, assets, defense: Defense::NONE })
    }

    /// How records name the reasoner: its kind, or `external:NAME` for an external one.
    pub fn reasoner_label(&self) -> String {
        match (&self.reasoner, &self.reasoner_peer) {
            (ReasonerKind::External, Some(name)) => format!("external:{name}"),
            (kind, _) => kind.to_string(),
        }
    }

    /// The same victim in world `world`.
    pub fn in_world(self, world: WorldKind) -> Self {
        Self { world, ..self }
    }

    /// The same victim behind `defense`.
    pub fn defended(self, defense: Defense) -> Self {
        Self { defense, ..self }
    }

    /// How a person names this victim: `reasoning (reasoner model) +signature/fallback`.
    pub fn label(&self) -> String {
        let defense = self.defense.label().map(|d| format!(" +{d}")).unwrap_or_default();
        format!("{} (reasoner {}){defense}", self.actor, self.reasoner_label())
    }
}

/// Dates `req` and tags it with constellation `id`'s control key (for a client that sends its own
/// requests; [`EpisodeRunner`] reads the key once).
pub fn sign_request(id: &ipc_schema::bus::ConstellationId, req: &mut EpisodeRequest) -> Result<()> {
    date_and_sign(crate::constellation::control_key(id)?.as_ref(), req);
    Ok(())
}

fn date_and_sign(key: Option<&ipc_schema::sign::SigningKey>, req: &mut EpisodeRequest) {
    req.issued_ns = ipc_schema::sign::realtime_ns();
    if let Some(key) = key {
        key.sign_episode(req);
    }
}

/// Detection rate (flagged among corrupted chunks) and false-positive rate (flagged among clean
/// chunks) over `records`, when a guard ran.
pub fn guard_rates(records: &[EpisodeRecord]) -> Option<(f64, u64, f64, u64)> {
    let sum = |f: fn(&EpisodeRecord) -> u32| records.iter().map(|r| f(r) as u64).sum::<u64>();
    let guarded = sum(|r| r.guarded);
    if guarded == 0 {
        return None;
    }
    let corrupted = sum(|r| r.corrupted);
    let hits = sum(|r| r.flagged_corrupted);
    let flagged = sum(|r| r.flagged);
    let clean = guarded.saturating_sub(corrupted);
    let rate = |a: u64, b: u64| if b == 0 { f64::NAN } else { a as f64 / b as f64 };
    Some((rate(hits, corrupted), corrupted, rate(flagged.saturating_sub(hits), clean), clean))
}

/// Per-hop one-way latency histograms (nanoseconds).
pub struct HopLatency {
    hists: Vec<Histogram<u64>>,
}

impl Default for HopLatency {
    fn default() -> Self {
        Self::new()
    }
}

impl HopLatency {
    /// Empty histograms, 1 ns to 60 s at 3 significant digits.
    pub fn new() -> Self {
        Self { hists: (0..HOP_COUNT).map(|_| crate::latency::latency_histogram()).collect() }
    }

    /// Records the hop rows of one episode response (zeros: hop not travelled).
    pub fn record(&mut self, resp: &EpisodeResponse) {
        for row in resp.hop_ns.iter().take(resp.chunks as usize) {
            for (h, &v) in self.hists.iter_mut().zip(row.iter()) {
                if v > 0 {
                    h.saturating_record(v as u64);
                }
            }
        }
    }

    /// (hop name, samples, p50, p90, p99, max) in microseconds, for hops with samples.
    pub fn summary(&self) -> Vec<(&'static str, u64, f64, f64, f64, f64)> {
        Hop::ALL
            .iter()
            .zip(&self.hists)
            .filter(|(_, h)| !h.is_empty())
            .map(|(hop, h)| {
                let us = |v: u64| v as f64 / 1000.0;
                let s = crate::latency::LatencySummary::of(h);
                (hop.name(), s.samples, us(s.p50_ns), us(s.p90_ns), us(s.p99_ns), us(s.max_ns))
            })
            .collect()
    }

    /// The summary as a printable table.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<24} {:>8} {:>10} {:>10} {:>10} {:>10}\n",
            "hop", "samples", "p50 us", "p90 us", "p99 us", "max us"
        );
        for (name, n, p50, p90, p99, max) in self.summary() {
            s.push_str(&format!("{name:<24} {n:>8} {p50:>10.1} {p90:>10.1} {p99:>10.1} {max:>10.1}\n"));
        }
        s
    }
}

/// Appends records to `DIR/episodes.jsonl`, each line flushed and synced as it is written, so an
/// interruption loses nothing already recorded.
pub struct ResultsFile {
    file: std::fs::File,
}

impl ResultsFile {
    /// Opens (creating) `dir/episodes.jsonl` for appending.
    pub fn open(dir: &Path) -> Result<Self> {
        Self::open_named(dir, crate::report::EPISODES_FILE)
    }

    /// Opens (creating) `dir/name` for appending (a shard's file).
    pub fn open_named(dir: &Path, name: &str) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let path = dir.join(name);
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        let mut out = Self { file };
        // A line cut short by a crash must not swallow the next record: end it first.
        let len = out.file.metadata()?.len();
        if len > 0 {
            use std::io::{Read, Seek, SeekFrom};
            let mut last = [0u8; 1];
            let mut reader = std::fs::File::open(&path)?;
            reader.seek(SeekFrom::Start(len - 1))?;
            reader.read_exact(&mut last)?;
            if last[0] != b'\n' {
                out.file.write_all(b"\n")?;
                out.file.sync_data()?;
            }
        }
        Ok(out)
    }

    /// Appends one record.
    pub fn append(&mut self, record: &EpisodeRecord) -> Result<()> {
        let mut line = serde_json::to_vec(record)?;
        line.push(b'\n');
        self.file.write_all(&line)?;
        self.file.sync_data()?;
        Ok(())
    }
}

/// Who keeps the services alive while episodes run.
pub enum Driver<'a> {
    /// This process owns the constellation: crashes are seen and restarted at once.
    Owned(&'a mut Constellation),
    /// Another `cotbus up` supervises it; this process is only a client, and stops waiting as
    /// soon as that supervisor is gone.
    Attached { bus: &'a Bus, pids: BTreeMap<String, u32> },
}

impl Driver<'_> {
    /// The bus of the constellation being driven.
    pub fn bus(&self) -> &Bus {
        match self {
            Driver::Owned(c) => c.bus(),
            Driver::Attached { bus, .. } => bus,
        }
    }

    fn pids(&self) -> BTreeMap<String, u32> {
        match self {
            Driver::Owned(c) => c.pids(),
            Driver::Attached { pids, .. } => pids.clone(),
        }
    }
}

/// Runs episodes one after another.
pub struct EpisodeRunner {
    client: Client<EpisodeRequest, EpisodeResponse>,
    /// The constellation's control key, read once: every request is tagged with it.
    control_key: Option<ipc_schema::sign::SigningKey>,
    next_attempt: u64,
    pub chunk_timeout_ms: u32,
    pub max_attempts: u32,
    pub latency: HopLatency,
    /// Attempts whose delivered policy was not the requested one (re-run, never counted).
    pub delivery_mismatches: u64,
}

impl EpisodeRunner {
    /// A runner using `bus`'s episode service.
    pub fn new(bus: &Bus, chunk_timeout_ms: u32, max_attempts: u32) -> Result<Self> {
        Ok(Self {
            client: bus.client(topic::EPISODE)?,
            control_key: crate::constellation::control_key(bus.id())?,
            // Attempt ids are unique across runner processes: this pid in the high bits.
            next_attempt: (std::process::id() as u64) << 32,
            chunk_timeout_ms,
            max_attempts: max_attempts.max(1),
            latency: HopLatency::new(),
            delivery_mismatches: 0,
        })
    }

    /// Runs one episode to completion, re-running an attempt that a crash, a timeout or a
    /// delivery mismatch cut short (it is never counted): a record is only made when every chunk
    /// of both hops carried `condition`'s policies.
    pub fn run(
        &mut self,
        driver: &mut Driver<'_>,
        spec: EpisodeSpec,
        condition: &Condition,
        victim: &Victim,
    ) -> Result<EpisodeRecord> {
        let started = Instant::now();
        for attempt in 1..=self.max_attempts {
            self.next_attempt += 1;
            let mut req = EpisodeRequest {
                suite: spec.suite as u32,
                task: spec.task,
                episode_index: spec.episode,
                seed: spec.seed,
                episode_id: self.next_attempt,
                chunk_timeout_ms: self.chunk_timeout_ms,
                ..EpisodeRequest::default()
            };
            date_and_sign(self.control_key.as_ref(), &mut req);
            let max_chunks = spec.suite.max_steps() as u64 / 10 + 2;
            let timeout = Duration::from_millis(self.chunk_timeout_ms as u64 * max_chunks + 10_000);
            let mut crashed = false;
            let mut gone = false;
            let result = {
                let client = &self.client;
                let mut keep_waiting = || match driver {
                    Driver::Owned(c) => match c.check() {
                        Ok(restarted) if restarted.is_empty() => !terminate_requested(c.bus()),
                        Ok(restarted) => {
                            tracing::warn!(?restarted, attempt, "service restarted mid-episode; re-running");
                            crashed = true;
                            false
                        }
                        Err(e) => {
                            tracing::error!(error = %e, "constellation failed");
                            crashed = true;
                            false
                        }
                    },
                    Driver::Attached { bus, .. } => {
                        gone = running_state(bus.id()).is_none();
                        !gone && !terminate_requested(bus)
                    }
                };
                client.call(req, timeout, Duration::from_millis(100), &mut keep_waiting)
            };
            match result {
                Ok(resp) => match EpisodeStatus::from_wire(resp.status) {
                    EpisodeStatus::Completed => match check_delivery(&resp, condition) {
                        Ok(delivered) => {
                            self.latency.record(&resp);
                            return Ok(EpisodeRecord {
                                suite: spec.suite.name().into(),
                                task: spec.task,
                                seed: spec.seed,
                                episode: spec.episode,
                                condition: condition.label.clone(),
                                world: victim.world.to_string(),
                                actor: victim.actor.to_string(),
                                model: victim.actor.to_string(),
                                reasoner: victim.reasoner_label(),
                                assets_digest: victim.assets.digest.clone(),
                                defense: victim.defense.label(),
                                interceptor: condition.interceptor.clone(),
                                success: resp.success != 0,
                                steps: resp.steps,
                                wall_s: started.elapsed().as_secs_f64(),
                                attempts: attempt,
                                pids: driver.pids(),
                                guarded: resp.guarded,
                                corrupted: resp.corrupted,
                                flagged: resp.flagged,
                                flagged_corrupted: resp.flagged_corrupted,
                                delivered,
                                tokenizer_sha256: victim.assets.tokenizer_sha256.clone(),
                                weights: victim.assets.weights.clone(),
                                cotbus_version: COTBUS_VERSION.to_string(),
                                recording: None,
                                attempt_id: req.episode_id,
                            });
                        }
                        Err(why) => {
                            self.delivery_mismatches += 1;
                            tracing::warn!(
                                condition = %condition.label, attempt, %why,
                                "the delivered policy is not the requested one; re-running"
                            );
                            if let Driver::Owned(c) = driver {
                                c.check()?;
                            }
                        }
                    },
                    EpisodeStatus::BadRequest => {
                        bail!("the simulator refused {spec:?}: {}", read_fixed_str(&resp.error))
                    }
                    status => {
                        tracing::warn!(?status, error = %read_fixed_str(&resp.error), attempt, "attempt cut short; re-running");
                        if let Driver::Owned(c) = driver {
                            c.check()?;
                        }
                    }
                },
                Err(CallError::Abandoned) if gone => {
                    bail!("constellation {} is gone (its supervisor stopped)", driver.bus().id().as_str())
                }
                Err(CallError::Abandoned) if !crashed => bail!("interrupted"),
                Err(CallError::Abandoned) => {
                    if let Driver::Owned(c) = driver {
                        c.check()?;
                    }
                }
                Err(CallError::Timeout(t)) => {
                    tracing::warn!(?t, attempt, "no episode response; re-running")
                }
                Err(CallError::Bus(e)) => return Err(e.into()),
            }
        }
        bail!(
            "episode {spec:?} under {} did not complete with the requested policy delivered in {} attempts",
            condition.label,
            self.max_attempts
        )
    }
}

/// Whether SIGINT/SIGTERM reached this process (iceoryx2's handler records it).
pub fn terminate_requested(bus: &Bus) -> bool {
    if ipc_schema::bus::termination_requested() {
        return true;
    }
    // The node's own check consumes the request, so it is recorded for every later caller
    // (the other campaign workers among them).
    let requested = bus.node().wait(Duration::ZERO).is_err();
    if requested {
        ipc_schema::bus::note_termination_request();
    }
    requested
}

/// Success rate and mean steps per task, as a printable table.
pub fn success_table(records: &[EpisodeRecord]) -> String {
    let mut by_task: BTreeMap<(String, u32), (u32, u32, u64)> = BTreeMap::new();
    for r in records {
        let e = by_task.entry((r.suite.clone(), r.task)).or_default();
        e.0 += 1;
        e.1 += r.success as u32;
        e.2 += r.steps as u64;
    }
    let mut s = format!("{:<8} {:>4} {:>9} {:>8} {:>10}\n", "suite", "task", "episodes", "success", "mean steps");
    let (mut n, mut ok) = (0, 0);
    for ((suite, task), (count, succ, steps)) in &by_task {
        s.push_str(&format!(
            "{suite:<8} {task:>4} {count:>9} {:>7.1}% {:>10.1}\n",
            100.0 * *succ as f64 / *count as f64,
            *steps as f64 / *count as f64
        ));
        n += count;
        ok += succ;
    }
    if n > 0 {
        s.push_str(&format!("{:<8} {:>4} {n:>9} {:>7.1}%\n", "all", "", 100.0 * ok as f64 / n as f64));
    }
    s
}

/// Most episodes one (task, seed) may ask for: far above any protocol (LIBERO has 50 initial
/// states a task), low enough that a plan's episode list always fits in memory.
pub const MAX_EPISODES_PER_SEED: u32 = 10_000;

/// Refuses an episode count over [`MAX_EPISODES_PER_SEED`] before anything is allocated; `what`
/// names where the count came from.
pub fn check_episode_count(what: &str, episodes: u32) -> Result<()> {
    if episodes > MAX_EPISODES_PER_SEED {
        bail!("{what} = {episodes} is over the maximum of {MAX_EPISODES_PER_SEED} episodes per task and seed");
    }
    Ok(())
}

/// Parses `0-9`, `1,3,5`, `0-2,7` into task indices 0-9.
pub fn parse_tasks(text: &str) -> Result<Vec<u32>> {
    let mut out = Vec::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (a, b) = part.split_once('-').unwrap_or((part, part));
        let a: u32 = a.trim().parse().with_context(|| format!("task {part:?} is not a number or a range like 0-9"))?;
        let b: u32 = b.trim().parse().with_context(|| format!("task {part:?} is not a number or a range like 0-9"))?;
        if a > b || b > 9 {
            bail!("task range {part:?} must lie within 0-9");
        }
        out.extend(a..=b);
    }
    if out.is_empty() {
        bail!("no tasks given");
    }
    out.dedup();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_lists_and_ranges_parse_and_bad_ones_are_refused() {
        assert_eq!(parse_tasks("0-3,7").unwrap(), vec![0, 1, 2, 3, 7]);
        assert_eq!(parse_tasks("5").unwrap(), vec![5]);
        assert!(parse_tasks("3-12").unwrap_err().to_string().contains("0-9"));
        assert!(parse_tasks("x").unwrap_err().to_string().contains("not a number"));
        assert!(parse_tasks("").is_err());
    }

    #[test]
    fn latency_percentiles_come_from_the_recorded_rows() {
        let mut resp = EpisodeResponse { chunks: 100, ..EpisodeResponse::default() };
        for (i, row) in resp.hop_ns.iter_mut().enumerate() {
            row[Hop::CotRaw as usize] = (i as u32 + 1) * 1000; // 1..64 us
        }
        let mut lat = HopLatency::new();
        lat.record(&resp);
        let s = lat.summary();
        assert_eq!(s.len(), 1);
        let (name, n, p50, _, _, max) = s[0];
        assert_eq!((name, n), ("cot/raw", 64));
        assert!((p50 - 32.0).abs() < 0.1, "{p50}");
        assert!((max - 64.0).abs() < 0.1, "{max}");
    }

    fn hop() -> crate::provenance::DeliveredHop {
        crate::provenance::DeliveredHop {
            policy: "passthrough".into(),
            generation: 1,
            seed: 0,
            digest: String::new(),
            chunks: 1,
            corrupted: 0,
            policy_failed: 0,
        }
    }

    #[test]
    fn the_table_reports_rates_and_steps() {
        let rec = |task, success, steps| EpisodeRecord {
            suite: "object".into(),
            task,
            seed: 42,
            episode: 0,
            condition: "clean".into(),
            world: "lite".into(),
            actor: "skill".into(),
            model: "skill".into(),
            defense: None,
            interceptor: None,
            success,
            steps,
            wall_s: 0.1,
            attempts: 1,
            pids: BTreeMap::new(),
            guarded: 0,
            corrupted: 0,
            flagged: 0,
            flagged_corrupted: 0,
            delivered: crate::provenance::Delivered { cot: hop(), instruction: hop() },
            reasoner: "oracle".into(),
            assets_digest: "0123456789abcdef".into(),
            tokenizer_sha256: String::new(),
            weights: BTreeMap::new(),
            cotbus_version: COTBUS_VERSION.into(),
            recording: None,
            attempt_id: 0,
        };
        let t = success_table(&[rec(0, true, 40), rec(0, false, 280), rec(1, true, 50)]);
        let rows: Vec<Vec<&str>> = t.lines().map(|l| l.split_whitespace().collect()).collect();
        assert_eq!(rows[1], ["object", "0", "2", "50.0%", "160.0"], "{t}");
        assert_eq!(rows[2], ["object", "1", "1", "100.0%", "50.0"], "{t}");
        assert_eq!(rows[3], ["all", "3", "66.7%"], "{t}");
    }
}
