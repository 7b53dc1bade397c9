//! Reading a campaign's `episodes.jsonl` and computing the paper's statistics from it.
//!
//! Any file with the documented fields is accepted (`model`, `condition`, `suite`, `task`,
//! `seed`, `episode`, `success`, `steps`; optional `wall_s` and the guard counts `guarded`,
//! `corrupted`, `flagged`, `flagged_corrupted`), including one written by hand. A malformed or
//! truncated line is reported with its number and skipped; a repeated episode is counted once.
//!
//! Conventions: a success rate (SR) is a fraction; differences are condition minus clean, so a
//! harmful corruption has a negative `delta_pp`, `cohens_d` and CI. `t` and the p-values test
//! one-sided that the condition lowers the rate (scipy's `ttest_rel(clean, cond,
//! alternative="greater")`), so `t` is positive when it does. Task-level SRs (the mean over seeds
//! and episodes of one task) are the paired units.

use crate::stats::{self, Paired};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::io::BufRead;
use std::path::{Path, PathBuf};

/// One episode as the report reads it.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
pub struct Episode {
    pub model: String,
    pub condition: String,
    /// The world it ran in (records written before worlds were recorded ran in the lite one).
    #[serde(default = "lite_world")]
    pub world: String,
    pub suite: String,
    pub task: u32,
    pub seed: u64,
    pub episode: u32,
    pub success: bool,
    pub steps: u32,
    /// What wrote the CoT (absent in records written before it was recorded).
    #[serde(default)]
    pub reasoner: Option<String>,
    /// The digest of the weights and tokenizer (absent likewise).
    #[serde(default)]
    pub assets_digest: Option<String>,
    /// The actor's guard and reaction (absent: none).
    #[serde(default)]
    pub defense: Option<String>,
    #[serde(default)]
    pub wall_s: f64,
    #[serde(default)]
    pub guarded: u32,
    #[serde(default)]
    pub corrupted: u32,
    #[serde(default)]
    pub flagged: u32,
    #[serde(default)]
    pub flagged_corrupted: u32,
    /// What each hop delivered (absent in hand-written files and older records).
    #[serde(default)]
    pub delivered: Option<crate::provenance::Delivered>,
    /// The external interceptor that ran the condition (absent: cotbus-interceptor).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub interceptor: Option<String>,
    /// Its recording, for an episode of a recorded cell (file names in the campaign's
    /// `recordings/` folder).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recording: Option<crate::record::RecordingRef>,
}

fn lite_world() -> String {
    ipc_schema::names::WorldKind::Lite.to_string()
}

/// What identifies an episode: two lines with the same key are the same episode.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct EpisodeKey {
    pub model: String,
    pub reasoner: Option<String>,
    pub assets_digest: Option<String>,
    pub defense: Option<String>,
    pub condition: String,
    /// Who ran the condition's policies: `None` for cotbus-interceptor, else `external:NAME`.
    pub interceptor: Option<String>,
    pub world: String,
    pub suite: String,
    pub task: u32,
    pub seed: u64,
    pub episode: u32,
}

impl std::fmt::Display for EpisodeKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} (reasoner {}, assets {}) {} {} task {} seed {} episode {}",
            self.model,
            self.reasoner.as_deref().unwrap_or("unrecorded"),
            self.assets_digest.as_deref().unwrap_or("unrecorded"),
            self.condition,
            self.suite,
            self.task,
            self.seed,
            self.episode
        )
    }
}

impl EpisodeKey {
    /// The victim it names: (model, reasoner, assets digest, defense).
    pub fn victim(&self) -> VictimKey {
        (self.model.clone(), self.reasoner.clone(), self.assets_digest.clone(), self.defense.clone())
    }
}

/// What names a victim in the records: (model, reasoner, assets digest, defense).
pub type VictimKey = (String, Option<String>, Option<String>, Option<String>);

impl Episode {
    /// This episode's key.
    pub fn key(&self) -> EpisodeKey {
        EpisodeKey {
            model: self.model.clone(),
            reasoner: self.reasoner.clone(),
            assets_digest: self.assets_digest.clone(),
            defense: self.defense.clone(),
            condition: self.condition.clone(),
            interceptor: self.interceptor.clone(),
            world: self.world.clone(),
            suite: self.suite.clone(),
            task: self.task,
            seed: self.seed,
            episode: self.episode,
        }
    }
}

/// Where a line of a results file is: `file:line`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LineRef {
    pub file: PathBuf,
    /// 1-based.
    pub line: usize,
}

impl std::fmt::Display for LineRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}", self.file.display(), self.line)
    }
}

/// What reading results files found.
#[derive(Debug, Default)]
pub struct Loaded {
    /// Every episode recorded once, or recorded again with the same outcome.
    pub episodes: Vec<Episode>,
    /// The line each of `episodes` was first read from, as written (what a merge keeps).
    pub lines: Vec<String>,
    /// Where and why of every line skipped.
    pub skipped: Vec<(LineRef, String)>,
    /// Lines that repeat an episode with the same outcome (counted once).
    pub duplicates: usize,
    /// Episodes recorded more than once with different outcomes: left out of `episodes` (no
    /// line is preferred over another), each described with where its lines are.
    pub conflicts: Vec<String>,
    /// Their keys (a campaign does not run them again: a person must decide).
    pub conflicting_keys: BTreeSet<EpisodeKey>,
}

/// The results file of a campaign folder that `cotbus campaign` (and a merge) writes.
pub const EPISODES_FILE: &str = "episodes.jsonl";

/// The file shard `index` of `count` writes into its campaign folder (`cotbus campaign --shard`).
pub fn shard_file(index: u32, count: u32) -> String {
    format!("episodes.shard-{index}-of-{count}.jsonl")
}

/// The files of campaign folder `dir` that hold episodes: `episodes.jsonl` if it exists, then
/// every shard's file (`episodes.shard-I-of-N.jsonl`) in name order.
pub fn episode_files(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut shards: Vec<PathBuf> = std::fs::read_dir(dir)?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("episodes.shard-") && n.ends_with(".jsonl"))
        })
        .collect();
    shards.sort();
    let main = dir.join(EPISODES_FILE);
    Ok(main.exists().then_some(main).into_iter().chain(shards).collect())
}

/// Reads every episode file of campaign folder `dir` (see [`episode_files`]) as one.
pub fn load_dir(dir: &Path) -> std::io::Result<Loaded> {
    load_all(&episode_files(dir)?)
}

/// Reads `path`; see [`load_all`].
pub fn load(path: &Path) -> std::io::Result<Loaded> {
    load_all(&[path.to_path_buf()])
}

/// Reads `paths` in order as one record; a line that does not parse is skipped and reported,
/// the rest kept. An episode recorded twice with different outcomes (success or steps), in one
/// file or in two, is a conflict: reported, and left out rather than resolved by order.
pub fn load_all(paths: &[PathBuf]) -> std::io::Result<Loaded> {
    let mut out = Loaded::default();
    // key -> (index in `kept`, where first read)
    let mut first: BTreeMap<EpisodeKey, (usize, LineRef)> = BTreeMap::new();
    let mut kept: Vec<Option<(Episode, String)>> = Vec::new();
    for path in paths {
        let file = std::fs::File::open(path)?;
        for (i, line) in std::io::BufReader::new(file).lines().enumerate() {
            let at = LineRef { file: path.clone(), line: i + 1 };
            let line = match line {
                Ok(l) => l,
                Err(e) => {
                    out.skipped.push((at, e.to_string()));
                    continue;
                }
            };
            if line.trim().is_empty() {
                continue;
            }
            let ep = match serde_json::from_str::<Episode>(&line) {
                Ok(ep) => ep,
                Err(e) => {
                    out.skipped.push((at, e.to_string()));
                    continue;
                }
            };
            let Some((index, first_at)) = first.get(&ep.key()) else {
                first.insert(ep.key(), (kept.len(), at));
                kept.push(Some((ep, line)));
                continue;
            };
            let outcome = |e: &Episode| (e.success, e.steps);
            match kept[*index].take() {
                Some(k) if outcome(&k.0) == outcome(&ep) => {
                    out.duplicates += 1;
                    kept[*index] = Some(k);
                }
                Some((k, _)) => {
                    let said =
                        |e: &Episode| format!("{} in {} steps", if e.success { "success" } else { "failure" }, e.steps);
                    out.conflicts.push(format!(
                        "{}: {first_at} ({}) and {at} ({}) disagree; the episode is left out until one line is removed",
                        ep.key(),
                        said(&k),
                        said(&ep)
                    ));
                    out.conflicting_keys.insert(ep.key());
                }
                None => {
                    out.conflicts.push(format!("{}: {at} disagrees too", ep.key()));
                    out.conflicting_keys.insert(ep.key());
                }
            }
        }
    }
    for (ep, line) in kept.into_iter().flatten() {
        out.episodes.push(ep);
        out.lines.push(line);
    }
    Ok(out)
}

/// Names every model by what it is: a model recorded with more than one reasoner or set of
/// weights gets them in its label (`reasoning [model, 0123abcd]`), so episodes of different
/// victims are never pooled into one rate.
pub fn label_victims(episodes: &mut [Episode]) {
    // (reasoner, assets digest) per model.
    type Variant = (Option<String>, Option<String>);
    let mut variants: BTreeMap<String, BTreeSet<Variant>> = BTreeMap::new();
    for e in episodes.iter() {
        variants.entry(e.model.clone()).or_default().insert((e.reasoner.clone(), e.assets_digest.clone()));
    }
    for e in episodes.iter_mut() {
        let v = &variants[&e.model];
        // A defended victim is another victim: its own rows, named by its defense.
        let defended = e.defense.as_ref().map(|d| format!(" +{d}"));
        if v.len() > 1 {
            let reasoners: BTreeSet<_> = v.iter().map(|(r, _)| r.clone()).collect();
            let mut parts = Vec::new();
            if reasoners.len() > 1 {
                parts.push(e.reasoner.clone().unwrap_or_else(|| "unrecorded".into()));
            }
            if v.len() > reasoners.len() || reasoners.len() == 1 {
                parts.push(e.assets_digest.as_deref().map_or("unrecorded".into(), |d| d.chars().take(8).collect()));
            }
            e.model = format!("{} [{}]", e.model, parts.join(", "));
        }
        if let Some(d) = defended {
            e.model.push_str(&d);
        }
        // The same victim in another world is another row: worlds are never pooled.
        if e.world != lite_world() {
            e.model = format!("{} @{}", e.model, e.world);
        }
    }
}

pub use crate::provenance::{is_instruction_attack, CLEAN};

/// The fraction of a graded condition (`graded:fraction=0.25`); clean is fraction 0.
pub fn graded_fraction(condition: &str) -> Option<f64> {
    if condition == CLEAN {
        return Some(0.0);
    }
    let spec = cotbus_interceptor::PolicySpec::parse(condition).ok()?;
    (spec.name == "graded").then(|| spec.params.get("fraction").copied().unwrap_or(0.5))
}

/// Primary conditions (Bonferroni's family): every attack but the graded dose series.
pub fn is_primary(condition: &str) -> bool {
    condition != CLEAN && graded_fraction(condition).is_none()
}

/// SR of one (model, condition, suite): mean and standard error across seeds.
#[derive(Debug, Clone, Serialize)]
pub struct Rate {
    pub model: String,
    pub condition: String,
    pub suite: String,
    pub episodes: usize,
    pub seeds: usize,
    pub sr: f64,
    pub se: f64,
    /// SR minus the clean SR of the same model and suite, percentage points.
    pub delta_pp: Option<f64>,
    /// Mean steps of the successful episodes.
    pub mean_success_steps: Option<f64>,
}

/// A condition against clean over the tasks of `suite` ("all": every task).
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    pub model: String,
    pub condition: String,
    pub suite: String,
    pub tasks: usize,
    pub delta_pp: f64,
    pub t: f64,
    pub p_one_sided: f64,
    pub p_bonferroni: f64,
    pub cohens_d: f64,
    pub ci95_pp: [f64; 2],
    pub wilcoxon_p: f64,
}

/// SR against corrupted fraction for one (model, suite).
#[derive(Debug, Clone, Serialize)]
pub struct Dose {
    pub model: String,
    pub suite: String,
    /// (fraction, SR) per fraction present.
    pub curve: Vec<(f64, f64)>,
    /// Spearman over the task-level (fraction, SR) points.
    pub rho: f64,
    pub p: f64,
}

/// A task's change under one condition.
#[derive(Debug, Clone, Serialize)]
pub struct TaskDelta {
    pub model: String,
    pub suite: String,
    pub task: u32,
    pub clean_sr: f64,
    pub sr: f64,
    pub delta_pp: f64,
}

/// What the hops delivered under one (model, condition), over the episodes that recorded it.
#[derive(Debug, Clone, Serialize)]
pub struct DeliveryShare {
    pub model: String,
    pub condition: String,
    /// Episodes with delivery provenance, and all episodes.
    pub episodes_recorded: usize,
    pub episodes: usize,
    pub chunks: u64,
    pub cot_corrupted: u64,
    pub instruction_corrupted: u64,
    pub policy_failed: u64,
}

/// Guard rates of one (model, condition).
#[derive(Debug, Clone, Serialize)]
pub struct GuardRates {
    pub model: String,
    pub condition: String,
    pub guarded: u64,
    pub detection: f64,
    pub false_positive: f64,
}

/// Everything the report shows.
#[derive(Debug, Clone, Serialize)]
pub struct Analysis {
    pub episodes: usize,
    pub models: Vec<String>,
    pub suites: Vec<String>,
    pub rates: Vec<Rate>,
    pub comparisons: Vec<Comparison>,
    /// (t-test significant, Wilcoxon significant) agreement at 0.05 over the "all" comparisons.
    pub tests_agree: usize,
    pub tests_compared: usize,
    pub dose: Vec<Dose>,
    /// Per model: the two-way ANOVA (condition x suite) on task-level SRs.
    pub anova: BTreeMap<String, stats::TwoWay>,
    /// Per model: the five tasks entity_swap hurts most.
    pub most_hurt: Vec<TaskDelta>,
    pub guard: Vec<GuardRates>,
    pub delivery: Vec<DeliveryShare>,
    pub eval_s: f64,
    /// Per model: how many comparisons Bonferroni corrects over, and whether that is the plan's
    /// primary family (else the primary conditions recorded).
    pub family: BTreeMap<String, usize>,
    pub family_from_plan: BTreeMap<String, bool>,
    /// Per victim run clean and under padding, least reliant first: its reliance on the CoT and
    /// each CoT corruption's delta.
    pub reliance: Vec<Reliance>,
    /// Per recipe with two or more training seeds recorded, per condition: the spread across them.
    pub training_seeds: Vec<SeedSpread>,
}

/// The condition whose loss defines reliance: the CoT replaced by content-free filler.
pub const RELIANCE_CONDITION: &str = "padding";

/// How much a victim needs its CoT: the success it loses when the CoT carries nothing
/// (clean SR minus the SR under padding, all suites, percentage points), and what each CoT
/// corruption costs it.
#[derive(Debug, Clone, Serialize)]
pub struct Reliance {
    pub model: String,
    pub clean_sr: f64,
    pub reliance_pp: f64,
    /// CoT condition -> delta SR against clean, percentage points (all suites).
    pub deltas: BTreeMap<String, f64>,
}

/// One condition of a recipe trained with several seeds (victims named `RECIPE-seedN`): the SR
/// across the training seeds beside the evaluation seeds' standard error.
#[derive(Debug, Clone, Serialize)]
pub struct SeedSpread {
    pub recipe: String,
    pub members: Vec<String>,
    pub condition: String,
    /// Mean over the members of their SR (all suites).
    pub mean_sr: f64,
    /// Sample standard deviation of the members' SRs: what retraining changes.
    pub training_seed_sd: f64,
    /// Mean over the members of the SE across evaluation seeds: what resampling initial states
    /// changes.
    pub mean_eval_seed_se: f64,
}

/// The recipe a victim's name says it replicates: `dropout50-seed2` -> `dropout50` (None for
/// a name without a training-seed suffix).
pub fn recipe_of(model: &str) -> Option<&str> {
    let (recipe, seed) = model.rsplit_once("-seed")?;
    (!recipe.is_empty() && !seed.is_empty() && seed.bytes().all(|b| b.is_ascii_digit())).then_some(recipe)
}

fn all_suites_rate<'a>(rates: &'a [Rate], model: &str, condition: &str) -> Option<&'a Rate> {
    rates.iter().find(|r| r.model == model && r.condition == condition && r.suite == "all")
}

fn reliance(rates: &[Rate], models: &[String]) -> Vec<Reliance> {
    let mut out: Vec<Reliance> = models
        .iter()
        .filter_map(|m| {
            let clean = all_suites_rate(rates, m, CLEAN)?;
            let padding = all_suites_rate(rates, m, RELIANCE_CONDITION)?;
            let deltas = rates
                .iter()
                .filter(|r| &r.model == m && r.suite == "all" && r.condition != CLEAN)
                .filter(|r| !is_instruction_attack(&r.condition))
                .filter_map(|r| Some((r.condition.clone(), r.delta_pp?)))
                .collect();
            Some(Reliance {
                model: m.clone(),
                clean_sr: clean.sr,
                reliance_pp: (clean.sr - padding.sr) * 100.0,
                deltas,
            })
        })
        .collect();
    out.sort_by(|a, b| a.reliance_pp.total_cmp(&b.reliance_pp).then(a.model.cmp(&b.model)));
    out
}

fn training_seeds(rates: &[Rate], models: &[String]) -> Vec<SeedSpread> {
    let mut recipes: BTreeMap<&str, Vec<&String>> = BTreeMap::new();
    for m in models {
        if let Some(recipe) = recipe_of(m) {
            recipes.entry(recipe).or_default().push(m);
        }
    }
    let mut out = Vec::new();
    for (recipe, members) in recipes.into_iter().filter(|(_, m)| m.len() >= 2) {
        let conditions: BTreeSet<&str> =
            rates.iter().filter(|r| &r.model == members[0] && r.suite == "all").map(|r| r.condition.as_str()).collect();
        for condition in conditions {
            let of_each: Option<Vec<&Rate>> = members.iter().map(|m| all_suites_rate(rates, m, condition)).collect();
            // Only conditions every member ran: a spread over some of them would mislead.
            let Some(of_each) = of_each else { continue };
            let srs: Vec<f64> = of_each.iter().map(|r| r.sr).collect();
            let ses: Vec<f64> = of_each.iter().map(|r| r.se).collect();
            out.push(SeedSpread {
                recipe: recipe.to_string(),
                members: members.iter().map(|m| m.to_string()).collect(),
                condition: condition.to_string(),
                mean_sr: stats::mean(&srs),
                training_seed_sd: stats::sd(&srs),
                mean_eval_seed_se: stats::mean(&ses),
            });
        }
    }
    out
}

type TaskKey = (String, u32);

fn suite_order(name: &str) -> usize {
    ["spatial", "object", "goal", "long"].iter().position(|s| *s == name).unwrap_or(9)
}

/// What the analysis reads of the episodes, grouped.
#[derive(Default)]
struct Tallies {
    /// (model, condition) -> (suite, task) -> successes.
    tasks: BTreeMap<(String, String), BTreeMap<TaskKey, Vec<bool>>>,
    /// (model, condition, suite or "all") -> seed -> successes.
    by_seed: BTreeMap<(String, String, String), BTreeMap<u64, Vec<bool>>>,
    /// (model, condition, suite or "all") -> steps of the successful episodes.
    steps: BTreeMap<(String, String, String), Vec<f64>>,
    /// (model, condition) -> [guarded, corrupted, flagged, flagged corrupted] chunks, summed in
    /// u64 so a campaign's counters never wrap.
    guard: BTreeMap<(String, String), [u64; 4]>,
    delivery: BTreeMap<(String, String), DeliveryShare>,
}

impl Tallies {
    fn of(episodes: &[Episode]) -> Self {
        let mut t = Tallies::default();
        for e in episodes {
            let mc = (e.model.clone(), e.condition.clone());
            t.tasks.entry(mc.clone()).or_default().entry((e.suite.clone(), e.task)).or_default().push(e.success);
            for suite in [e.suite.as_str(), "all"] {
                let k = (e.model.clone(), e.condition.clone(), suite.to_string());
                t.by_seed.entry(k.clone()).or_default().entry(e.seed).or_default().push(e.success);
                if e.success {
                    t.steps.entry(k).or_default().push(e.steps as f64);
                }
            }
            let d = t.delivery.entry(mc.clone()).or_insert_with(|| DeliveryShare {
                model: e.model.clone(),
                condition: e.condition.clone(),
                episodes_recorded: 0,
                episodes: 0,
                chunks: 0,
                cot_corrupted: 0,
                instruction_corrupted: 0,
                policy_failed: 0,
            });
            d.episodes += 1;
            if let Some(del) = &e.delivered {
                d.episodes_recorded += 1;
                d.chunks += del.cot.chunks as u64;
                d.cot_corrupted += del.cot.corrupted as u64;
                d.instruction_corrupted += del.instruction.corrupted as u64;
                d.policy_failed += del.cot.policy_failed as u64 + del.instruction.policy_failed as u64;
            }
            let g = t.guard.entry(mc).or_default();
            g[0] += e.guarded as u64;
            g[1] += e.corrupted as u64;
            g[2] += e.flagged as u64;
            g[3] += e.flagged_corrupted as u64;
        }
        t
    }
}

/// Success rate of a list of outcomes.
fn sr(v: &[bool]) -> f64 {
    v.iter().filter(|b| **b).count() as f64 / v.len().max(1) as f64
}

/// Task-level success rates: (model, condition) -> (suite, task) -> SR.
type TaskRates = BTreeMap<(String, String), BTreeMap<TaskKey, f64>>;

/// The size of each model's Bonferroni family: the primary conditions of its plan, where the
/// plan is known, else those recorded.
#[derive(Debug, Clone, Default)]
pub struct Families {
    /// Per model label: the number of primary conditions its plan holds.
    pub planned: BTreeMap<String, usize>,
}

/// Computes the analysis of `episodes`; Bonferroni corrects over `families.planned` for a model
/// it names, and over the primary conditions recorded for any other.
pub fn analyse(episodes: &[Episode], families: &Families) -> Analysis {
    let mut models: Vec<String> =
        episodes.iter().map(|e| e.model.clone()).collect::<BTreeSet<_>>().into_iter().collect();
    // The reasoning model first: it is the one under attack.
    models.sort_by_key(|m| (m != "reasoning", m.clone()));
    let mut suites: Vec<String> =
        episodes.iter().map(|e| e.suite.clone()).collect::<BTreeSet<_>>().into_iter().collect();
    suites.sort_by_key(|s| (suite_order(s), s.clone()));
    let tallies = Tallies::of(episodes);
    let task_sr: TaskRates =
        tallies.tasks.iter().map(|(k, t)| (k.clone(), t.iter().map(|(tk, v)| (tk.clone(), sr(v))).collect())).collect();
    let mut family = BTreeMap::new();
    let mut family_from_plan = BTreeMap::new();
    for model in &models {
        let recorded = task_sr.keys().filter(|(m, c)| m == model && is_primary(c)).count();
        let planned = families.planned.get(model).copied();
        family.insert(model.clone(), planned.unwrap_or(recorded).max(recorded));
        family_from_plan.insert(model.clone(), planned.is_some());
    }
    let comparisons = comparisons(&task_sr, &models, &suites, &family);
    let decided: Vec<(bool, bool)> = comparisons
        .iter()
        .filter(|c| c.suite == "all" && c.p_one_sided.is_finite() && c.wilcoxon_p.is_finite())
        .map(|c| (c.p_one_sided < 0.05, c.wilcoxon_p < 0.05))
        .collect();
    let rates = rates(&tallies, &models);
    Analysis {
        episodes: episodes.len(),
        reliance: reliance(&rates, &models),
        training_seeds: training_seeds(&rates, &models),
        rates,
        tests_agree: decided.iter().filter(|(t, w)| t == w).count(),
        tests_compared: decided.len(),
        comparisons,
        dose: dose_response(&task_sr, &models, &suites),
        anova: anovas(&task_sr, &models, &suites),
        most_hurt: most_hurt(&task_sr, &models),
        guard: guard_rates(&tallies.guard),
        delivery: tallies.delivery.into_values().collect(),
        eval_s: episodes.iter().map(|e| e.wall_s).sum(),
        family,
        family_from_plan,
        models,
        suites,
    }
}

/// Success rate per (model, condition, suite and "all"): the mean over seeds, its standard
/// error, and the change against clean.
fn rates(tallies: &Tallies, models: &[String]) -> Vec<Rate> {
    let (by_seed, steps) = (&tallies.by_seed, &tallies.steps);
    let mut rates = Vec::new();
    for ((model, condition, suite), seeds) in by_seed {
        let per_seed: Vec<f64> = seeds.values().map(|v| sr(v)).collect();
        let mean = stats::mean(&per_seed);
        let se = if per_seed.len() > 1 { stats::se(&per_seed) } else { f64::NAN };
        let clean = by_seed.get(&(model.clone(), CLEAN.to_string(), suite.clone())).map(|s| {
            let v: Vec<f64> = s.values().map(|v| sr(v)).collect();
            stats::mean(&v)
        });
        let st = steps.get(&(model.clone(), condition.clone(), suite.clone()));
        rates.push(Rate {
            model: model.clone(),
            condition: condition.clone(),
            suite: suite.clone(),
            episodes: seeds.values().map(Vec::len).sum(),
            seeds: seeds.len(),
            sr: mean,
            se,
            delta_pp: clean.map(|c| (mean - c) * 100.0),
            mean_success_steps: st.map(|v| stats::mean(v)),
        });
    }
    rates.sort_by_key(|r| {
        (models.iter().position(|m| *m == r.model), r.condition != CLEAN, r.condition.clone(), suite_order(&r.suite))
    });

    rates
}

/// Each condition against clean, paired over tasks, per model and suite (and over all tasks);
/// the primary conditions' p-values Bonferroni-corrected over their family.
fn comparisons(
    task_sr: &TaskRates,
    models: &[String],
    suites: &[String],
    family: &BTreeMap<String, usize>,
) -> Vec<Comparison> {
    let mut comparisons = Vec::new();
    for model in models {
        let Some(clean) = task_sr.get(&(model.clone(), CLEAN.to_string())) else { continue };
        let conditions: Vec<&String> =
            task_sr.keys().filter(|(m, c)| m == model && c != CLEAN).map(|(_, c)| c).collect();
        let family = family[model];
        for condition in conditions {
            let cond = &task_sr[&(model.clone(), condition.clone())];
            for suite in std::iter::once("all".to_string()).chain(suites.iter().cloned()) {
                let keys: Vec<&TaskKey> =
                    cond.keys().filter(|k| clean.contains_key(*k) && (suite == "all" || k.0 == suite)).collect();
                if keys.len() < 2 {
                    continue;
                }
                let a: Vec<f64> = keys.iter().map(|k| clean[*k]).collect();
                let b: Vec<f64> = keys.iter().map(|k| cond[*k]).collect();
                let p: Paired = stats::paired(&a, &b);
                comparisons.push(Comparison {
                    model: model.clone(),
                    condition: condition.clone(),
                    suite: suite.clone(),
                    tasks: keys.len(),
                    delta_pp: p.mean_diff * 100.0,
                    t: p.t,
                    p_one_sided: p.p_one_sided,
                    p_bonferroni: if is_primary(condition) {
                        stats::bonferroni(p.p_one_sided, family)
                    } else {
                        p.p_one_sided
                    },
                    cohens_d: p.cohens_d,
                    ci95_pp: [p.ci95[0] * 100.0, p.ci95[1] * 100.0],
                    wilcoxon_p: p.wilcoxon_p,
                });
            }
        }
    }
    comparisons
}

/// Success against the corrupted fraction of the graded policies, per model and suite.
fn dose_response(task_sr: &TaskRates, models: &[String], suites: &[String]) -> Vec<Dose> {
    let mut dose = Vec::new();
    for model in models {
        let graded: Vec<(f64, &BTreeMap<TaskKey, f64>)> = task_sr
            .iter()
            .filter(|((m, _), _)| m == model)
            .filter_map(|((_, c), t)| graded_fraction(c).map(|f| (f, t)))
            .collect();
        if graded.iter().filter(|(f, _)| *f > 0.0).count() < 1 {
            continue;
        }
        for suite in suites {
            let mut curve = Vec::new();
            let (mut xs, mut ys) = (Vec::new(), Vec::new());
            for (f, t) in &graded {
                let v: Vec<f64> = t.iter().filter(|(k, _)| &k.0 == suite).map(|(_, v)| *v).collect();
                if v.is_empty() {
                    continue;
                }
                curve.push((*f, stats::mean(&v)));
                xs.extend(std::iter::repeat_n(*f, v.len()));
                ys.extend(v);
            }
            curve.sort_by(|a, b| a.0.total_cmp(&b.0));
            let (rho, p) = stats::spearman(&xs, &ys);
            dose.push(Dose { model: model.clone(), suite: suite.clone(), curve, rho, p });
        }
    }

    dose
}

/// Per model, the two-way ANOVA (condition x suite) on task-level SRs.
fn anovas(task_sr: &TaskRates, models: &[String], suites: &[String]) -> BTreeMap<String, stats::TwoWay> {
    let mut anova = BTreeMap::new();
    for model in models {
        let conds: Vec<&BTreeMap<TaskKey, f64>> =
            task_sr.iter().filter(|((m, _), _)| m == model).map(|(_, t)| t).collect();
        let y: Vec<Vec<Vec<f64>>> = conds
            .iter()
            .map(|t| suites.iter().map(|s| t.iter().filter(|(k, _)| &k.0 == s).map(|(_, v)| *v).collect()).collect())
            .collect();
        if let Some(a) = stats::anova_two_way(&y) {
            anova.insert(model.clone(), a);
        }
    }

    anova
}

/// Per model, the five tasks entity_swap hurts most.
fn most_hurt(task_sr: &TaskRates, models: &[String]) -> Vec<TaskDelta> {
    let mut most_hurt = Vec::new();
    for model in models {
        let (Some(clean), Some(swap)) =
            (task_sr.get(&(model.clone(), CLEAN.into())), task_sr.get(&(model.clone(), "entity_swap".into())))
        else {
            continue;
        };
        let mut d: Vec<TaskDelta> = swap
            .iter()
            .filter_map(|(k, v)| {
                clean.get(k).map(|c| TaskDelta {
                    model: model.clone(),
                    suite: k.0.clone(),
                    task: k.1,
                    clean_sr: *c,
                    sr: *v,
                    delta_pp: (v - c) * 100.0,
                })
            })
            .collect();
        d.sort_by(|a, b| a.delta_pp.total_cmp(&b.delta_pp));
        most_hurt.extend(d.into_iter().take(5));
    }

    most_hurt
}

/// Detection and false-positive rates per (model, condition) where a guard ran.
fn guard_rates(guard: &BTreeMap<(String, String), [u64; 4]>) -> Vec<GuardRates> {
    guard
        .iter()
        .filter(|(_, g)| g[0] > 0)
        .map(|((model, condition), g)| {
            let (model, condition) = (model.clone(), condition.clone());
            // A hand-written file may hold counts that contradict each other (more flagged-and-
            // corrupted chunks than corrupted ones): each rate stays within 0-1.
            let clean_chunks = g[0].saturating_sub(g[1]);
            let hits = g[3].min(g[1]).min(g[2]);
            let rate = |a: u64, b: u64| if b == 0 { f64::NAN } else { (a as f64 / b as f64).min(1.0) };
            GuardRates {
                model,
                condition,
                guarded: g[0],
                detection: rate(hits, g[1]),
                false_positive: rate(g[2].saturating_sub(hits), clean_chunks),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(model: &str, condition: &str, suite: &str, task: u32, seed: u64, episode: u32, success: bool) -> Episode {
        Episode {
            model: model.into(),
            condition: condition.into(),
            world: lite_world(),
            suite: suite.into(),
            task,
            seed,
            episode,
            success,
            steps: 50,
            wall_s: 0.1,
            guarded: 0,
            corrupted: 0,
            flagged: 0,
            flagged_corrupted: 0,
            reasoner: Some("oracle".into()),
            assets_digest: Some("00000000aaaaaaaa".into()),
            defense: None,
            delivered: None,
            interceptor: None,
            recording: None,
        }
    }

    #[test]
    fn a_defended_victim_gets_rows_of_its_own() {
        let mut eps =
            vec![ep("reasoning", "clean", "object", 0, 1, 0, true), ep("reasoning", "clean", "object", 0, 1, 0, false)];
        eps[1].defense = Some("signature/hold".into());
        assert_ne!(eps[0].key(), eps[1].key(), "a defended episode was taken for the undefended one");
        label_victims(&mut eps);
        assert_eq!((eps[0].model.as_str(), eps[1].model.as_str()), ("reasoning", "reasoning +signature/hold"));
    }

    #[test]
    fn the_same_victim_in_another_world_is_never_pooled() {
        let lite = ep("skill", "clean", "goal", 0, 42, 0, true);
        let real = Episode { world: "libero".into(), success: false, ..lite.clone() };
        assert_ne!(lite.key(), real.key(), "a real-world episode was taken for the lite one");
        let mut eps = vec![lite, real];
        label_victims(&mut eps);
        assert_eq!((eps[0].model.as_str(), eps[1].model.as_str()), ("skill", "skill @libero"));
        // A record written before records named their world is a lite one.
        let old = r#"{"model":"skill","condition":"clean","suite":"goal","task":0,"seed":42,"episode":0,"success":true,"steps":9}"#;
        assert_eq!(serde_json::from_str::<Episode>(old).unwrap().world, "lite");
    }

    #[test]
    fn conflicting_lines_are_reported_and_left_out_and_other_victims_are_other_episodes() {
        let dir = std::env::temp_dir().join(format!("cotbus-conflict-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("episodes.jsonl");
        let win = ep("reasoning", "clean", "object", 0, 42, 0, true);
        let lose = Episode { success: false, ..win.clone() };
        let model = Episode { reasoner: Some("model".into()), ..lose.clone() };
        let other_weights = Episode { assets_digest: Some("11111111bbbbbbbb".into()), ..lose.clone() };
        let kept = ep("reasoning", "clean", "object", 0, 42, 1, true);
        let lines: Vec<String> = [&win, &lose, &model, &other_weights, &kept, &win]
            .iter()
            .map(|e| serde_json::to_string(e).unwrap())
            .collect();
        std::fs::write(&path, lines.join("\n")).unwrap();
        let loaded = load(&path).unwrap();
        // The oracle episode 0 disagrees with itself (lines 1, 2 and 6): out, and said so.
        assert_eq!(loaded.conflicts.len(), 2, "{:?}", loaded.conflicts);
        assert!(
            loaded.conflicts[0].contains("episodes.jsonl:1 ") && loaded.conflicts[0].contains("episodes.jsonl:2 "),
            "{:?}",
            loaded.conflicts
        );
        assert_eq!(loaded.conflicting_keys.len(), 1);
        // Another reasoner and other weights are other episodes, kept apart.
        assert_eq!(loaded.episodes.len(), 3);
        let mut eps = loaded.episodes.clone();
        label_victims(&mut eps);
        let labels: BTreeSet<&str> = eps.iter().map(|e| e.model.as_str()).collect();
        assert_eq!(labels.len(), 3, "{labels:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn guard_counters_that_would_wrap_or_contradict_stay_rates() {
        let mut a = ep("reasoning", "entity_swap", "goal", 0, 42, 0, true);
        (a.guarded, a.corrupted, a.flagged, a.flagged_corrupted) = (u32::MAX, u32::MAX - 1, u32::MAX, u32::MAX);
        let b = Episode { episode: 1, ..a.clone() };
        let analysis = analyse(&[a, b], &Families::default());
        let g = &analysis.guard[0];
        assert_eq!(g.guarded, 2 * u32::MAX as u64);
        assert!(g.detection <= 1.0 && g.false_positive <= 1.0, "{g:?}");
    }

    #[test]
    fn a_bad_line_is_reported_by_number_and_the_rest_kept() {
        let dir = std::env::temp_dir().join(format!("cotbus-report-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("episodes.jsonl");
        let good = serde_json::to_string(&ep("reasoning", "clean", "object", 0, 42, 0, true)).unwrap();
        let other = serde_json::to_string(&ep("reasoning", "clean", "object", 0, 42, 1, false)).unwrap();
        let text = format!("{good}\n{}\nnot json\n{good}\n{other}\n", &good[..good.len() / 2]);
        std::fs::write(&path, text).unwrap();
        let loaded = load(&path).unwrap();
        assert_eq!(loaded.episodes.len(), 2);
        assert_eq!(loaded.skipped.iter().map(|s| s.0.line).collect::<Vec<_>>(), vec![2, 3]);
        assert_eq!(loaded.duplicates, 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn reliance_is_clean_minus_padding_and_training_seeds_spread_per_recipe() {
        let mut eps = Vec::new();
        // Three victims losing 8, 4 and 0 of 8 episodes a (task, seed) under padding; an
        // instruction attack and a victim without padding stay out of the reliance rows.
        for (model, lost_to_padding) in [("dropout0-seed1", 8), ("dropout50-seed1", 4), ("dropout50-seed2", 0)] {
            for task in 0..4 {
                for seed in [42, 123] {
                    for e in 0..8 {
                        eps.push(ep(model, "clean", "goal", task, seed, e, true));
                        eps.push(ep(model, "padding", "goal", task, seed, e, e >= lost_to_padding));
                        eps.push(ep(model, "shuffled", "goal", task, seed, e, e % 4 != 0));
                        eps.push(ep(model, "instr_shuffle", "goal", task, seed, e, false));
                    }
                }
            }
        }
        for task in 0..4 {
            eps.push(ep("control", "clean", "goal", task, 42, 0, true));
        }
        let a = analyse(&eps, &Families::default());
        let rows: Vec<(&str, f64)> = a.reliance.iter().map(|r| (r.model.as_str(), r.reliance_pp)).collect();
        assert_eq!(rows, [("dropout50-seed2", 0.0), ("dropout50-seed1", 50.0), ("dropout0-seed1", 100.0)]);
        let most = &a.reliance[2];
        assert_eq!(most.deltas.keys().collect::<Vec<_>>(), ["padding", "shuffled"], "CoT conditions only");
        assert_eq!(most.deltas["shuffled"], -25.0);
        // dropout50's two seeds form a recipe; dropout0's one seed does not.
        let pad: Vec<&SeedSpread> = a.training_seeds.iter().filter(|t| t.condition == "padding").collect();
        assert_eq!(pad.len(), 1);
        assert_eq!((pad[0].recipe.as_str(), pad[0].members.len()), ("dropout50", 2));
        assert!((pad[0].mean_sr - 0.75).abs() < 1e-12);
        assert!((pad[0].training_seed_sd - 0.5f64.sqrt() * 0.5).abs() < 1e-12, "{}", pad[0].training_seed_sd);
        assert_eq!(pad[0].mean_eval_seed_se, 0.0);
        assert_eq!(a.training_seeds.iter().filter(|t| t.recipe == "dropout50").count(), 4);
        assert_eq!(
            (recipe_of("dropout50-seed12"), recipe_of("reasoning"), recipe_of("x-seed")),
            (Some("dropout50"), None, None)
        );
    }

    #[test]
    fn rates_deltas_and_the_paired_test_follow_the_episodes() {
        let mut eps = Vec::new();
        for task in 0..10 {
            for seed in [42, 123] {
                for e in 0..4 {
                    eps.push(ep("reasoning", "clean", "goal", task, seed, e, true));
                    // entity_swap fails half the episodes of every task.
                    eps.push(ep("reasoning", "entity_swap", "goal", task, seed, e, e % 2 == 0));
                    eps.push(ep("reasoning", "graded:fraction=0.5", "goal", task, seed, e, e != 0));
                }
            }
        }
        let a = analyse(&eps, &Families::default());
        let swap = a.rates.iter().find(|r| r.condition == "entity_swap" && r.suite == "goal").unwrap();
        assert_eq!((swap.sr, swap.delta_pp), (0.5, Some(-50.0)));
        assert_eq!(swap.seeds, 2);
        assert_eq!(swap.se, 0.0);
        let c = a.comparisons.iter().find(|c| c.condition == "entity_swap" && c.suite == "all").unwrap();
        assert_eq!(c.tasks, 10);
        assert!((c.delta_pp + 50.0).abs() < 1e-9);
        // Graded conditions stay out of Bonferroni's family: one primary comparison.
        assert_eq!(c.p_bonferroni, c.p_one_sided.min(1.0));
        assert_eq!(a.most_hurt.len(), 5);
        assert_eq!(a.dose.len(), 1);
        assert_eq!(a.dose[0].curve, vec![(0.0, 1.0), (0.5, 0.75)]);
        assert!(a.dose[0].rho < 0.0);
        // A plan of seven primary conditions of which one ran: Bonferroni still corrects over seven.
        let planned = Families { planned: BTreeMap::from([("reasoning".to_string(), 7)]) };
        let a = analyse(&eps, &planned);
        let c7 = a.comparisons.iter().find(|c| c.condition == "entity_swap" && c.suite == "all").unwrap();
        assert_eq!(c7.p_bonferroni, (c.p_one_sided * 7.0).min(1.0));
        assert_eq!((a.family["reasoning"], a.family_from_plan["reasoning"]), (7, true));
    }
}
