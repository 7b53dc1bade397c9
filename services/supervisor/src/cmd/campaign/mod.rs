//! `cotbus campaign --plan NAME|FILE --out DIR [--jobs N]`: every (model, condition, suite, task,
//! seed, episode) of a plan, on N constellations side by side. Each finished episode is appended
//! to `DIR/episodes.jsonl` at once (flushed and synced); the same command again skips every
//! episode already there, so an interruption loses at most the episodes in flight.
//!
//! `--shard I/N` runs one deterministic part of the plan (see [`shard`]); `--backend slurm` runs
//! the parts as a Slurm job array (see [`slurm`]); `cotbus campaign merge DIR` folds the parts'
//! files into `episodes.jsonl`. The report reads a folder's shard files with it.
//!
//! A plan is TOML: `name`, then `[[run]]` tables with `model` (the actor's decoder), `reasoner`
//! (oracle or model), `conditions` (policy specs; `clean` is passthrough; `instr_*` attack the
//! instruction hop, everything else the CoT hop), `suites`, `tasks` ("0-9"), `seeds`, `episodes`.

use crate::config::ConstellationConfig;
use crate::constellation::Constellation;
use crate::episodes::{check_episode_count, parse_tasks, Driver, EpisodeRunner, EpisodeSpec, ResultsFile, Victim};
use crate::provenance::{Condition, Defense};
use crate::report::{load_dir, EpisodeKey, VictimKey, EPISODES_FILE};
use anyhow::{bail, Context, Result};
use cotbus_simulator::Suite;
use indicatif::{ProgressBar, ProgressStyle};
use ipc_schema::names::{Actor, Guard, InterceptedHop, Reaction, ReasonerKind, WorldKind};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

mod shard;
mod slurm;
pub use shard::{merge, Merged, Shard};

/// A campaign plan.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    pub name: String,
    pub run: Vec<PlanRun>,
}

/// One block of a plan: a model under a list of conditions.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PlanRun {
    /// The actor: expert, skill, reasoning, control or a member of the victim zoo.
    pub model: Actor,
    /// What writes the CoT: oracle, model, or `external:NAME` (a peer of yours, named as it
    /// announces itself).
    #[serde(default = "oracle")]
    pub reasoner: PlanReasoner,
    pub conditions: Vec<String>,
    pub suites: Vec<Suite>,
    #[serde(default = "all_tasks")]
    pub tasks: String,
    /// The actor's guard (none, entity, signature, consistency) and what it does with a
    /// rejected CoT (execute, hold, fallback, regenerate): a defended victim is another victim.
    #[serde(default = "no_guard")]
    pub guard: Guard,
    #[serde(default = "execute")]
    pub on_reject: Reaction,
    /// Who runs the conditions' policies: builtin (cotbus-interceptor) or `external:NAME`, a
    /// peer of yours (docs/python.md); its policies are its own.
    #[serde(default)]
    pub interceptor: ipc_schema::Slot,
    pub seeds: Vec<u64>,
    pub episodes: u32,
    /// The world: lite (the default) or libero (the benchmark's own scenes; the seeds choose
    /// the fixture sampler's draw, the episodes LIBERO's init states).
    #[serde(default = "lite")]
    pub world: WorldKind,
    /// Cells to record (docs/recording.md), into `OUT/recordings/`: recording every episode of
    /// a paper run is too much.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record: Option<RecordCells>,
}

/// The cells of a run whose episodes are recorded: the first `episodes` of each (task, seed)
/// of these conditions, suites and tasks.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RecordCells {
    pub conditions: Vec<String>,
    /// Default: the run's suites.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub suites: Vec<Suite>,
    /// Default: the run's tasks.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tasks: Option<String>,
    #[serde(default = "one_episode")]
    pub episodes: u32,
}

fn one_episode() -> u32 {
    1
}

impl RecordCells {
    /// Whether `spec` of `condition` (as the plan writes it) is recorded.
    fn holds(&self, run: &PlanRun, condition: &str, spec: &EpisodeSpec) -> Result<bool> {
        let suites = if self.suites.is_empty() { &run.suites } else { &self.suites };
        let tasks = parse_tasks(self.tasks.as_deref().unwrap_or(&run.tasks))?;
        Ok(self.conditions.iter().any(|c| c == condition)
            && suites.contains(&spec.suite)
            && tasks.contains(&spec.task)
            && spec.episode < self.episodes)
    }
}

fn oracle() -> PlanReasoner {
    PlanReasoner { kind: ReasonerKind::Oracle, peer: None }
}

/// A plan's reasoner: a kind, with the name an external one announces (`external:NAME`).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct PlanReasoner {
    pub kind: ReasonerKind,
    pub peer: Option<String>,
}

impl std::fmt::Display for PlanReasoner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.peer {
            Some(name) => write!(f, "{}:{name}", self.kind),
            None => write!(f, "{}", self.kind),
        }
    }
}

impl std::str::FromStr for PlanReasoner {
    type Err = ipc_schema::names::UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.split_once(':') {
            Some(("external", name)) if ipc_schema::names::is_peer_name(name) => {
                Ok(Self { kind: ReasonerKind::External, peer: Some(name.to_string()) })
            }
            _ => Ok(Self { kind: s.parse()?, peer: None }),
        }
    }
}

impl Serialize for PlanReasoner {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for PlanReasoner {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        String::deserialize(d)?.parse().map_err(serde::de::Error::custom)
    }
}

impl PlanRun {
    /// The run's victim (without its defense), its digests read from the installed files.
    fn victim(&self, plan: &str) -> Result<Victim> {
        let mut v = Victim::installed(self.model.clone(), self.reasoner.kind)
            .with_context(|| format!("plan {plan:?}, model {} under reasoner {}", self.model, self.reasoner))?;
        v.reasoner_peer = self.reasoner.peer.clone();
        Ok(v.in_world(self.world))
    }
}

fn lite() -> WorldKind {
    WorldKind::Lite
}

fn no_guard() -> Guard {
    Guard::None
}

fn execute() -> Reaction {
    Reaction::Execute
}

fn all_tasks() -> String {
    "0-9".into()
}

const BUILTIN: &[(&str, &str)] = &[
    ("smoke", include_str!("../../../../../plans/smoke.toml")),
    ("paper", include_str!("../../../../../plans/paper.toml")),
    ("demo", include_str!("../../../../../plans/demo.toml")),
];

/// The plan named `name` (built in) or in the file `name`.
pub fn load_plan(name: &str) -> Result<Plan> {
    let (text, origin) = match BUILTIN.iter().find(|(n, _)| *n == name) {
        Some((_, text)) => (text.to_string(), format!("built-in plan {name}")),
        None => (
            std::fs::read_to_string(name)
                .with_context(|| format!("no built-in plan {name:?} (smoke, paper, demo) and no such file"))?,
            name.to_string(),
        ),
    };
    toml::from_str(&text).with_context(|| format!("{origin}: not a valid plan"))
}

/// The file in a campaign folder that holds the plan the campaign last ran there: the report
/// reads it to know which episodes are missing and which conditions form Bonferroni's family.
pub const PLAN_FILE: &str = "plan.toml";

/// Writes `plan` to `out/plan.toml` (aside, then renamed over, so a reader never sees half).
fn record_plan(plan: &Plan, out: &Path) -> Result<()> {
    let text = toml::to_string(plan).context("writing the plan as TOML")?;
    let path = out.join(PLAN_FILE);
    let tmp = out.join(format!(".{PLAN_FILE}.{}.tmp", std::process::id()));
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &path).with_context(|| format!("writing {}", path.display()))
}

/// The plan recorded in the campaign folder `dir`, if there is one.
pub fn recorded_plan(dir: &Path) -> Result<Option<Plan>> {
    let path = dir.join(PLAN_FILE);
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    toml::from_str(&text).map(Some).with_context(|| format!("{}: not a valid plan", path.display()))
}

/// What a campaign folder holds against its plan: the episodes the plan has that are not
/// recorded, per cell, and the size of each victim's primary family.
#[derive(Debug, Clone, Default)]
pub struct Coverage {
    /// Episodes the plan holds.
    pub planned: u64,
    /// (victim, condition, suite) -> episodes of the plan not recorded; a condition that
    /// cannot run here (llm_adversarial without an endpoint) is listed whole.
    pub missing: BTreeMap<(String, String, String), u64>,
    /// Per victim (model, reasoner, assets digest, defense, as the records name them): the
    /// number of the plan's primary conditions, which Bonferroni corrects over.
    pub families: BTreeMap<VictimKey, usize>,
    /// Recorded episodes that are not the plan's: other conditions, or other victims (other
    /// weights, or records without provenance, which name no reasoner or weights).
    pub outside_plan: u64,
}

impl Coverage {
    /// Episodes of the plan not recorded.
    pub fn missing_episodes(&self) -> u64 {
        self.missing.values().sum()
    }
}

/// Compares `plan` with the keys `done` recorded. A condition that needs an endpoint
/// (llm_adversarial) counts as missing for each of its episodes not recorded.
pub fn coverage(plan: &Plan, done: &BTreeSet<EpisodeKey>) -> Result<Coverage> {
    let mut cov = Coverage::default();
    // Every episode of the plan, once: what is not recorded is missing, what is recorded but
    // not among them is outside the plan.
    let (everything, _) = remaining(plan, &BTreeSet::new(), None, None)?;
    let mut planned_keys = BTreeSet::new();
    for b in &everything {
        for s in &b.specs {
            let key = key_of(&b.victim, &b.condition, s);
            if !done.contains(&key) {
                let cell = (b.victim.label(), b.condition.label.clone(), s.suite.name().to_string());
                *cov.missing.entry(cell).or_default() += 1;
            }
            planned_keys.insert(key);
        }
    }
    cov.outside_plan =
        done.iter().filter(|k| !planned_keys.contains(*k) && !k.condition.starts_with("llm_adversarial")).count()
            as u64;
    // The victims' digests are read once each (they hash the weights).
    let mut installed: BTreeMap<(Actor, PlanReasoner), Victim> = BTreeMap::new();
    for run in &plan.run {
        let victim = match installed.get(&(run.model.clone(), run.reasoner.clone())) {
            Some(v) => v.clone(),
            None => {
                let v = run.victim(&plan.name)?;
                installed.insert((run.model.clone(), run.reasoner.clone()), v.clone());
                v
            }
        }
        .defended(Defense { guard: run.guard, on_reject: run.on_reject });
        let per_suite = parse_tasks(&run.tasks)?.len() as u64 * run.seeds.len() as u64 * run.episodes as u64;
        cov.planned += run.conditions.len() as u64 * run.suites.len() as u64 * per_suite;
        let key = victim_key(&victim);
        *cov.families.entry(key.clone()).or_default() +=
            run.conditions.iter().filter(|c| crate::report::is_primary(c)).count();
        // llm_adversarial is not among `everything` without an endpoint: count it from the keys.
        for text in run.conditions.iter().filter(|c| c.starts_with("llm_adversarial")) {
            for suite in &run.suites {
                let recorded = done
                    .iter()
                    .filter(|k| k.victim() == key && &k.condition == text && k.suite == suite.name())
                    .count() as u64;
                let left = per_suite.saturating_sub(recorded);
                if left > 0 {
                    *cov.missing.entry((victim.label(), text.clone(), suite.name().to_string())).or_default() += left;
                }
            }
        }
    }
    Ok(cov)
}

/// A block of work: one (victim, condition, suite, task), its episodes to run.
#[derive(Debug, Clone)]
struct Block {
    victim: Victim,
    condition: Condition,
    /// Who runs the condition's policies.
    interceptor: ipc_schema::Slot,
    specs: Vec<EpisodeSpec>,
    /// Its episodes are recorded (on a recording constellation).
    record: bool,
}

/// Most episodes one plan may hold, checked before any list of them is built.
pub const MAX_PLAN_EPISODES: u64 = 10_000_000;

/// What is left to run of `plan`, given the keys of the episodes already recorded; and the
/// conditions skipped (llm_adversarial without an endpoint).
fn remaining(
    plan: &Plan,
    done: &BTreeSet<EpisodeKey>,
    llm: Option<cotbus_interceptor::LlmEndpoint>,
    shard: Option<Shard>,
) -> Result<(Vec<Block>, Vec<String>)> {
    let mut total: u64 = 0;
    for run in &plan.run {
        check_episode_count(&format!("plan {:?}, model {}: episodes", plan.name, run.model), run.episodes)?;
        if run.reasoner.kind == ReasonerKind::External && run.reasoner.peer.is_none() {
            bail!("plan {:?}: name the external reasoner (`reasoner = \"external:NAME\"`), as for a model", plan.name);
        }
        if run.interceptor == ipc_schema::Slot::External(None) {
            bail!(
                "plan {:?}: name the external interceptor (`interceptor = \"external:NAME\"`), as for a model",
                plan.name
            );
        }
        if run.model == Actor::External(None) {
            // The records name the peer that ran; the plan must name it too, so that a resumed
            // campaign recognises its episodes and never counts another peer's as its own.
            bail!(
                "plan {:?}: name the external actor (`model = \"external:NAME\"`, NAME as it announces itself)",
                plan.name
            );
        }
        let cells = run.conditions.len() as u64 * run.suites.len() as u64 * parse_tasks(&run.tasks)?.len() as u64;
        total = total.saturating_add(cells.saturating_mul(run.seeds.len() as u64).saturating_mul(run.episodes as u64));
    }
    if total > MAX_PLAN_EPISODES {
        bail!("plan {:?} holds {total} episodes, over the maximum of {MAX_PLAN_EPISODES}", plan.name);
    }
    let mut blocks = Vec::new();
    let mut skipped = Vec::new();
    for run in &plan.run {
        let victim = run.victim(&plan.name)?.defended(Defense { guard: run.guard, on_reject: run.on_reject });
        for text in &run.conditions {
            if text.starts_with("llm_adversarial") && llm.is_none() {
                skipped.push(format!("{}/{text}", run.model));
                continue;
            }
            let condition = if run.interceptor.is_external() {
                Condition::parse_external(text)?.run_by(&run.interceptor)
            } else {
                Condition::parse_with(text, llm.as_ref())?
            };
            for &suite in &run.suites {
                for task in parse_tasks(&run.tasks)? {
                    let specs: Vec<EpisodeSpec> = run
                        .seeds
                        .iter()
                        .flat_map(|&seed| {
                            (0..run.episodes).map(move |episode| EpisodeSpec { suite, task, seed, episode })
                        })
                        .filter(|s| {
                            let key = key_of(&victim, &condition, s);
                            !done.contains(&key) && shard.is_none_or(|shard| shard.holds(&key))
                        })
                        .collect();
                    // A recorded cell's episodes are a block of their own: they need a
                    // recording constellation.
                    let mut recorded = Vec::new();
                    let mut plain = Vec::new();
                    for spec in specs {
                        match &run.record {
                            Some(cells) if cells.holds(run, text, &spec)? => recorded.push(spec),
                            _ => plain.push(spec),
                        }
                    }
                    for (specs, record) in [(recorded, true), (plain, false)] {
                        if !specs.is_empty() {
                            blocks.push(Block {
                                victim: victim.clone(),
                                condition: condition.clone(),
                                interceptor: run.interceptor.clone(),
                                specs,
                                record,
                            });
                        }
                    }
                }
            }
        }
    }
    Ok((blocks, skipped))
}

/// How the records of `victim` name it.
fn victim_key(victim: &Victim) -> VictimKey {
    (
        victim.actor.to_string(),
        Some(victim.reasoner_label()),
        Some(victim.assets.digest.clone()),
        victim.defense.label(),
    )
}

/// The key a record of `spec` run by `victim` under `condition` will have.
fn key_of(victim: &Victim, condition: &Condition, spec: &EpisodeSpec) -> EpisodeKey {
    let (model, reasoner, assets_digest, defense) = victim_key(victim);
    EpisodeKey {
        model,
        reasoner,
        assets_digest,
        defense,
        condition: condition.label.clone(),
        interceptor: condition.interceptor.clone(),
        world: victim.world.to_string(),
        suite: spec.suite.name().to_string(),
        task: spec.task,
        seed: spec.seed,
        episode: spec.episode,
    }
}

/// The prefix of the constellation ids of the campaign writing into `out`: derived from the
/// folder, so a rerun after a killed supervisor finds (and removes) its predecessor's leftovers.
fn id_prefix(out: &Path) -> Result<String> {
    use sha2::Digest;
    let canonical = out.canonicalize().with_context(|| format!("resolving {}", out.display()))?;
    let hash = sha2::Sha256::digest(canonical.as_os_str().as_encoded_bytes());
    Ok(format!("c{}", hash[..4].iter().map(|b| format!("{b:02x}")).collect::<String>()))
}

/// What a process does in a campaign folder, for its locks (see [`shard`]).
#[derive(Debug, Clone, Copy)]
pub(crate) enum LockKind {
    /// The whole plan, or a merge: no shard may run meanwhile.
    Whole,
    /// One shard: other shards may run beside it, not the same one.
    Shard(Shard),
    /// Submitting shards to a scheduler and following them: one follower at a time.
    Follow,
}

/// The locks of campaign folder `out` for `kind` (advisory `flock`s, released when this
/// process exits however it exits), or says who holds the one that is taken.
pub(crate) fn lock_dir(out: &Path, kind: LockKind) -> Result<Vec<nix::fcntl::Flock<std::fs::File>>> {
    use nix::fcntl::FlockArg::{LockExclusiveNonblock, LockSharedNonblock};
    let wanted: Vec<(String, nix::fcntl::FlockArg, &str)> = match kind {
        LockKind::Whole => {
            vec![(
                ".campaign.lock".into(),
                LockExclusiveNonblock,
                "another campaign (run whole, a shard of it, or a merge)",
            )]
        }
        LockKind::Shard(shard) => vec![
            (".campaign.lock".into(), LockSharedNonblock, "another campaign (run whole, or a merge)"),
            (shard.lock_file(), LockExclusiveNonblock, "another campaign running the same shard"),
        ],
        LockKind::Follow => {
            vec![(".campaign.follow.lock".into(), LockExclusiveNonblock, "another campaign following its Slurm array")]
        }
    };
    let mut held = Vec::new();
    for (name, how, who) in wanted {
        held.push(lock_file(&out.join(name), how, who)?);
    }
    Ok(held)
}

fn lock_file(path: &Path, how: nix::fcntl::FlockArg, who: &str) -> Result<nix::fcntl::Flock<std::fs::File>> {
    use std::io::{Read, Write};
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .append(true)
        .open(path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    match nix::fcntl::Flock::lock(file, how) {
        Ok(mut lock) => {
            // The holders' pids, for the message a refused process prints (a shared lock has
            // several; the file is cleared by whoever takes it alone).
            if matches!(how, nix::fcntl::FlockArg::LockExclusiveNonblock) {
                lock.set_len(0)?;
            }
            writeln!(lock, "{}", std::process::id())?;
            Ok(lock)
        }
        Err((mut file, _)) => {
            let mut holders = String::new();
            let _ = file.read_to_string(&mut holders);
            let pids: Vec<&str> = holders.split_whitespace().collect();
            bail!(
                "{} is in use by {who} (pid {}); wait for it or stop it first",
                path.parent().unwrap_or(path).display(),
                pids.join(", ")
            )
        }
    }
}

/// `cotbus campaign`.
#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct Args {
    #[command(subcommand)]
    pub action: Option<Action>,
    #[command(flatten)]
    pub target: super::Target,
    /// Built-in plan (smoke, paper) or a plan file.
    #[arg(long, default_value = "smoke")]
    pub plan: String,
    /// Constellations side by side (with the Slurm backend: in each array task).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    #[arg(long, default_value = "runs/campaign")]
    pub out: PathBuf,
    /// Run only shard I of N (I from 0): the plan's remaining episodes whose key hashes to I,
    /// into `OUT/episodes.shard-I-of-N.jsonl`. Any scheduler can drive it (docs/cluster.md).
    #[arg(long)]
    pub shard: Option<Shard>,
    /// Where the episodes run: here, or as a Slurm job array (one shard a task) that this
    /// command submits, follows and merges.
    #[arg(long, value_enum, default_value_t = Backend::Local)]
    pub backend: Backend,
    #[command(flatten)]
    pub slurm: slurm::SlurmArgs,
}

/// Where a campaign's episodes run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Backend {
    Local,
    Slurm,
}

/// What `cotbus campaign` does besides running a plan.
#[derive(clap::Subcommand)]
pub enum Action {
    /// Fold the shards' files of a campaign folder into its episodes.jsonl, every episode once;
    /// an episode recorded with two outcomes is a conflict, and nothing is merged.
    Merge {
        /// The campaign folder.
        dir: PathBuf,
    },
}

/// Runs the plan into `--out`, or merges.
pub fn run(args: &Args) -> Result<()> {
    if let Some(Action::Merge { dir }) = &args.action {
        let m = merge(dir)?;
        println!(
            "{}: {} shard files merged; {} episodes in {EPISODES_FILE}{}{}",
            dir.display(),
            m.shard_files,
            m.episodes,
            if m.duplicates > 0 { format!(", {} repeated lines kept once", m.duplicates) } else { String::new() },
            if m.skipped > 0 {
                format!(", {} malformed lines moved to merge-skipped.txt", m.skipped)
            } else {
                String::new()
            },
        );
        return Ok(());
    }
    let plan = load_plan(&args.plan)?;
    match args.backend {
        Backend::Local => run_plan(&args.target.load()?, &plan, args.jobs, &args.out, args.shard),
        Backend::Slurm => {
            if args.shard.is_some() {
                bail!("--shard runs one shard here; --backend slurm runs them all (--shards N)");
            }
            slurm::run(args, &plan)
        }
    }
}

/// Runs `plan` into `out`: all of it, or with `shard` that shard's part.
pub fn run_plan(base: &ConstellationConfig, plan: &Plan, jobs: usize, out: &Path, shard: Option<Shard>) -> Result<()> {
    let plan = plan.clone();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let _lock = lock_dir(out, shard.map_or(LockKind::Whole, LockKind::Shard))?;
    record_plan(&plan, out)?;
    let prefix = match shard {
        None => id_prefix(out)?,
        Some(shard) => format!("{}-{}", id_prefix(out)?, shard.id_tag()),
    };
    // The locks say no other campaign runs this folder (or this shard): whatever a
    // constellation of ours left behind is a killed predecessor's.
    for id in crate::constellation::stale_ids() {
        if id.as_str().starts_with(&format!("{prefix}-")) && crate::constellation::reap_stale(&id) {
            eprintln!("removed the leftovers of constellation {} (its campaign was killed)", id.as_str());
        }
    }
    let done = recorded_keys(out)?;
    let recorded = done.len();
    let (blocks, skipped) = remaining(&plan, &done, base.llm_endpoint(), shard)?;
    for s in &skipped {
        eprintln!("skipped: {s} (no [llm] endpoint configured)");
    }
    let total: usize = blocks.iter().map(|b| b.specs.len()).sum();
    let part = shard.map(|s| format!(", shard {s}")).unwrap_or_default();
    eprintln!(
        "campaign {}{part}: {recorded} episodes recorded, {total} to run on {} constellation(s)",
        plan.name,
        jobs.max(1)
    );
    if total == 0 {
        return Ok(());
    }
    let file = shard.map_or(EPISODES_FILE.to_string(), |s| s.file());
    let path = out.join(&file);
    let results = Mutex::new(ResultsFile::open_named(out, &file)?);
    let queue = Mutex::new(blocks.into_iter().collect::<VecDeque<_>>());
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template("{pos}/{len} episodes [{bar:30}] {per_sec}, ETA {eta} {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let started = std::time::Instant::now();
    // Set when any worker stops on an error or an interruption: the others stop at their next
    // episode boundary.
    let stop = AtomicBool::new(false);
    std::thread::scope(|scope| -> Result<()> {
        let workers: Vec<_> = (0..jobs.max(1))
            .map(|k| {
                let (queue, results, bar, stop) = (&queue, &results, &bar, &stop);
                let id = format!("{prefix}-{k}");
                scope.spawn(move || {
                    let outcome = worker(base, out, &id, queue, results, bar, stop);
                    if outcome.is_err() {
                        stop.store(true, Ordering::Relaxed);
                    }
                    outcome
                })
            })
            .collect();
        let mut first_error = None;
        for w in workers {
            if let Err(e) = w.join().expect("campaign worker panicked") {
                first_error.get_or_insert(e);
            }
        }
        first_error.map_or(Ok(()), Err)
    })?;
    bar.finish_and_clear();
    let wall = started.elapsed().as_secs_f64();
    println!(
        "campaign {}: {total} episodes in {wall:.0} s ({:.2} episodes/s, {} constellation(s)); results in {}",
        plan.name,
        total as f64 / wall,
        jobs.max(1),
        path.display()
    );
    Ok(())
}

/// The keys of every episode recorded in campaign folder `out` (its episodes.jsonl and every
/// shard's file), saying what was skipped. An episode recorded with two outcomes counts as
/// recorded: it is not run again until a person has removed the wrong line.
fn recorded_keys(out: &Path) -> Result<BTreeSet<EpisodeKey>> {
    let loaded = load_dir(out).with_context(|| format!("reading the episodes of {}", out.display()))?;
    for (at, why) in &loaded.skipped {
        eprintln!("{at}: skipped (that episode runs again): {why}");
    }
    for conflict in &loaded.conflicts {
        eprintln!("conflict: {conflict}");
    }
    Ok(loaded.episodes.iter().map(|e| e.key()).chain(loaded.conflicting_keys.iter().cloned()).collect())
}

/// One constellation working through blocks; it restarts its constellation when a block needs
/// another model or reasoner.
fn worker(
    base: &ConstellationConfig,
    out: &Path,
    id: &str,
    queue: &Mutex<VecDeque<Block>>,
    results: &Mutex<ResultsFile>,
    bar: &ProgressBar,
    stop: &AtomicBool,
) -> Result<()> {
    // What the running constellation is made of, and it: another block's victim, defense or
    // interceptor, or a recorded block, needs another constellation.
    type MadeOf = (Actor, WorldKind, (ReasonerKind, Option<String>), Defense, ipc_schema::Slot, bool);
    type Running = (MadeOf, Constellation, Option<crate::record::Recorder>);
    let mut current: Option<Running> = None;
    while !stop.load(Ordering::Relaxed) {
        let Some(block) = queue.lock().expect("queue lock").pop_front() else { break };
        let model = block.victim.actor.clone();
        let made_of = (
            model.clone(),
            block.victim.world,
            (block.victim.reasoner, block.victim.reasoner_peer.clone()),
            block.victim.defense,
            block.interceptor.clone(),
            block.record,
        );
        if current.as_ref().is_none_or(|(m, _, _)| *m != made_of) {
            if let Some((_, mut c, recorder)) = current.take() {
                drop(recorder);
                c.stop();
            }
            let (_, world, (reasoner, reasoner_peer), defense, interceptor, record) = made_of.clone();
            let cfg = ConstellationConfig {
                id: id.to_string(),
                actor: model.clone(),
                world,
                reasoner,
                reasoner_peer,
                guard: defense.guard,
                on_reject: defense.on_reject,
                interceptor,
                record,
                ..base.clone()
            };
            let c = Constellation::start(&cfg).with_context(|| format!("starting constellation {}", cfg.id))?;
            let recorder = if record {
                Some(crate::record::Recorder::start(c.id(), &out.join(crate::record::CAMPAIGN_FOLDER))?)
            } else {
                None
            };
            current = Some((made_of, c, recorder));
        }
        let (_, c, recorder) = current.as_mut().expect("started above");
        for (hop, spec) in [InterceptedHop::Cot, InterceptedHop::Instruction].into_iter().zip(&block.condition.hops) {
            let spec = spec.as_ref().map(|s| s.to_short()).context("a campaign hop has a policy")?;
            c.set_policy(hop, &spec)?;
        }
        let mut runner = EpisodeRunner::new(c.bus(), c.config().chunk_timeout_ms, c.config().max_attempts)?;
        let mut driver = Driver::Owned(c);
        bar.set_message(format!("{} {}", model, block.condition.label));
        for spec in &block.specs {
            if stop.load(Ordering::Relaxed) {
                break;
            }
            let mut record = runner.run(&mut driver, *spec, &block.condition, &block.victim)?;
            if let Some(recorder) = recorder.as_ref() {
                recorder.attach(&mut record)?;
            }
            results.lock().expect("results lock").append(&record)?;
            bar.inc(1);
        }
    }
    if let Some((_, mut c, recorder)) = current.take() {
        drop(recorder);
        c.stop();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(text: &str) -> Plan {
        toml::from_str(text).unwrap()
    }

    #[test]
    fn the_same_actor_under_two_reasoners_is_two_sets_of_episodes() {
        let p = plan(
            "name = \"two\"\n[[run]]\nmodel = \"skill\"\nreasoner = \"oracle\"\nconditions = [\"clean\"]\n\
             suites = [\"object\"]\ntasks = \"0\"\nseeds = [42]\nepisodes = 2\n\
             [[run]]\nmodel = \"skill\"\nreasoner = \"model\"\nconditions = [\"clean\"]\n\
             suites = [\"object\"]\ntasks = \"0\"\nseeds = [42]\nepisodes = 2\n",
        );
        let (blocks, _) = remaining(&p, &BTreeSet::new(), None, None).unwrap();
        assert_eq!(blocks.iter().map(|b| b.specs.len()).sum::<usize>(), 4);
        // The oracle's episodes recorded: the learned reasoner's still run.
        let oracle = &blocks[0];
        let done: BTreeSet<EpisodeKey> =
            oracle.specs.iter().map(|s| key_of(&oracle.victim, &oracle.condition, s)).collect();
        let (left, _) = remaining(&p, &done, None, None).unwrap();
        assert_eq!(left.len(), 1);
        assert_eq!((left[0].victim.reasoner, left[0].specs.len()), (ReasonerKind::Model, 2));
        // Other weights are other episodes: a key with another digest does not count as done.
        let stale: BTreeSet<EpisodeKey> =
            done.iter().map(|k| EpisodeKey { assets_digest: Some("0000000000000000".into()), ..k.clone() }).collect();
        let (left, _) = remaining(&p, &stale, None, None).unwrap();
        assert_eq!(left.iter().map(|b| b.specs.len()).sum::<usize>(), 4);
    }

    #[test]
    fn the_same_victim_in_the_real_world_is_another_set_of_episodes() {
        let run = |world: &str| {
            format!(
                "[[run]]\nmodel = \"skill\"\nconditions = [\"clean\"]\nsuites = [\"goal\"]\ntasks = \"0\"\n\
                 seeds = [42]\nepisodes = 2\n{world}"
            )
        };
        let p = plan(&format!("name = \"worlds\"\n{}{}", run(""), run("world = \"libero\"\n")));
        let (blocks, _) = remaining(&p, &BTreeSet::new(), None, None).unwrap();
        assert_eq!(blocks.iter().map(|b| b.victim.world).collect::<Vec<_>>(), [WorldKind::Lite, WorldKind::Libero]);
        // The lite episodes recorded: the real world's still run, and the keys say which is which.
        let lite = &blocks[0];
        let done: BTreeSet<EpisodeKey> = lite.specs.iter().map(|s| key_of(&lite.victim, &lite.condition, s)).collect();
        assert!(done.iter().all(|k| k.world == "lite"));
        let (left, _) = remaining(&p, &done, None, None).unwrap();
        assert_eq!((left.len(), left[0].victim.world), (1, WorldKind::Libero));
        let real: Vec<EpisodeKey> =
            left[0].specs.iter().map(|s| key_of(&left[0].victim, &left[0].condition, s)).collect();
        assert!(real.iter().all(|k| k.world == "libero"));
        assert!(toml::from_str::<Plan>(&format!("name = \"bad\"\n{}", run("world = \"mars\"\n"))).is_err());
    }

    #[test]
    fn coverage_lists_the_cells_not_recorded_and_the_plans_family() {
        let p = plan(
            "name = \"part\"\n[[run]]\nmodel = \"skill\"\nconditions = [\"clean\", \"entity_swap\", \"llm_adversarial\", \
             \"graded:fraction=0.5\"]\nsuites = [\"object\"]\ntasks = \"0\"\nseeds = [42]\nepisodes = 2\n",
        );
        let (blocks, _) = remaining(&p, &BTreeSet::new(), None, None).unwrap();
        let clean = blocks.iter().find(|b| b.condition.label == "clean").unwrap();
        let done: BTreeSet<EpisodeKey> =
            clean.specs.iter().map(|s| key_of(&clean.victim, &clean.condition, s)).collect();
        let cov = coverage(&p, &done).unwrap();
        assert_eq!((cov.planned, cov.missing_episodes()), (8, 6));
        let missing: Vec<(&str, u64)> = cov.missing.iter().map(|((_, c, _), n)| (c.as_str(), *n)).collect();
        assert_eq!(missing, vec![("entity_swap", 2), ("graded:fraction=0.5", 2), ("llm_adversarial", 2)]);
        // entity_swap and llm_adversarial are primary, the graded series is not: a family of two,
        // whatever ran.
        assert_eq!(cov.families.values().copied().collect::<Vec<_>>(), vec![2]);
        let all: BTreeSet<EpisodeKey> =
            blocks.iter().flat_map(|b| b.specs.iter().map(|s| key_of(&b.victim, &b.condition, s))).collect();
        assert_eq!(coverage(&p, &all).unwrap().missing_episodes(), 2, "llm_adversarial never ran");
        // Records without provenance are not this plan's episodes, whatever their condition.
        let bare: BTreeSet<EpisodeKey> =
            all.iter().map(|k| EpisodeKey { reasoner: None, assets_digest: None, ..k.clone() }).collect();
        let cov = coverage(&p, &bare).unwrap();
        assert_eq!((cov.missing_episodes(), cov.outside_plan), (8, 6));
    }

    #[test]
    fn plans_too_large_are_refused_before_any_list_is_built() {
        let p = plan(
            "name = \"big\"\n[[run]]\nmodel = \"skill\"\nconditions = [\"clean\", \"entity_swap\"]\n\
             suites = [\"spatial\", \"object\", \"goal\", \"long\"]\nseeds = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]\n\
             episodes = 10000\n",
        );
        let e = remaining(&p, &BTreeSet::new(), None, None).err().unwrap().to_string();
        assert!(e.contains("10400000 episodes") && e.contains("maximum of 10000000"), "{e}");
    }
}
