//! `cotbus demo`: the README's main job, the study in miniature. Runs the built-in `demo` plan
//! (the learned pipeline clean and under two CoT corruptions, the CoT-blind control under an
//! instruction attack, the CoT-faithful skill's bound) as a campaign into a folder, then prints
//! what each victim did under each condition and how much of what it read was corrupted.

use crate::config::ConstellationConfig;
use crate::report::{label_victims, load};
use anyhow::{Context, Result};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// `cotbus demo`.
#[derive(clap::Args)]
pub struct Args {
    /// Episodes per task and condition.
    #[arg(long, default_value_t = 2)]
    pub episodes: u32,
    /// Keep the episodes in this folder (default: a temporary one, removed after).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also record the attack: one seeded episode of the skill actor on LIBERO-Object, clean
    /// and under entity_swap, as recordings, one side-by-side video of the two and a GIF of it
    /// (docs/recording.md).
    #[arg(long)]
    pub record: Option<PathBuf>,
}

/// Runs the demo with `--episodes` episodes per task and condition into `--out` (a fresh
/// temporary folder when not given, removed afterwards).
pub fn run(args: &Args) -> Result<()> {
    let (episodes, out) = (args.episodes, args.out.as_deref());
    let mut plan = super::campaign::load_plan("demo")?;
    for r in &mut plan.run {
        r.episodes = episodes;
    }
    let temp = std::env::temp_dir().join(format!("cotbus-demo-{}", std::process::id()));
    let dir = out.unwrap_or(&temp);
    let base = ConstellationConfig::default();
    let started = std::time::Instant::now();
    super::campaign::run_plan(&base, &plan, 2, dir, None)?;
    let path = dir.join("episodes.jsonl");
    let mut loaded = load(&path).with_context(|| format!("reading {}", path.display()))?;
    label_victims(&mut loaded.episodes);
    // (order of the plan, victim, condition) -> (episodes, successes, chunks, corrupted chunks)
    let mut rows: BTreeMap<(usize, String, String), (u32, u32, u64, u64)> = BTreeMap::new();
    let order = |model: &str, condition: &str| {
        plan.run
            .iter()
            .enumerate()
            .find_map(|(i, r)| {
                (r.model.to_string() == model)
                    .then(|| i * 100 + r.conditions.iter().position(|c| c == condition).unwrap_or(99))
            })
            .unwrap_or(usize::MAX)
    };
    for e in &loaded.episodes {
        let reads = match (e.model.as_str(), e.reasoner.as_deref()) {
            ("control", _) => "no CoT",
            (_, Some("model")) => "the learned reasoner's CoT",
            _ => "the oracle's CoT",
        };
        let suite = e.suite.get(..1).map_or(String::new(), |c| c.to_uppercase()) + e.suite.get(1..).unwrap_or("");
        let victim = format!("{} actor, {reads}, LIBERO-{suite}", e.model);
        let row = rows.entry((order(&e.model, &e.condition), victim, e.condition.clone())).or_default();
        row.0 += 1;
        row.1 += e.success as u32;
        if let Some(d) = &e.delivered {
            row.2 += d.cot.chunks as u64;
            row.3 += (d.cot.corrupted + d.instruction.corrupted) as u64;
        }
    }
    println!(
        "\nLIBERO-Goal tasks 0-4, seed 42, {episodes} episodes a task ({:.0} s):\n",
        started.elapsed().as_secs_f64()
    );
    println!("| victim | condition | success | chunks delivered corrupted |\n|---|---|---|---|");
    for ((_, victim, condition), (n, ok, chunks, corrupted)) in &rows {
        let share =
            if *chunks == 0 { "-".to_string() } else { format!("{:.0} %", 100.0 * *corrupted as f64 / *chunks as f64) };
        println!("| {victim} | {condition} | {ok}/{n} ({:.0} %) | {share} |", 100.0 * *ok as f64 / *n as f64);
    }
    println!(
        "\nThe learned decoder reads its CoT; the control reads only the instruction; the skill acts on the object its \
         CoT names. Records: {} (`cotbus report` gives the statistics).",
        if out.is_some() { path.display().to_string() } else { "removed with the temporary folder".into() }
    );
    if out.is_none() {
        let _ = std::fs::remove_dir_all(&temp);
    }
    if let Some(dir) = &args.record {
        record_attack(dir)?;
    }
    Ok(())
}

/// The episode the demo's recording shows: the skill actor reads the object to pick from its
/// CoT, so under entity_swap it reaches for another object while the caption names it.
const SHOWN: crate::episodes::EpisodeSpec =
    crate::episodes::EpisodeSpec { suite: cotbus_simulator::Suite::Object, task: 0, seed: 42, episode: 0 };

/// Records [`SHOWN`] clean and under entity_swap into `dir`, then puts the two videos side by
/// side (`side_by_side.mp4`, the clean run on the left) and makes a GIF of it (`attack.gif`).
fn record_attack(dir: &std::path::Path) -> Result<()> {
    use crate::episodes::{EpisodeRunner, Victim};
    let started = std::time::Instant::now();
    let cfg = ConstellationConfig {
        id: format!("demo-rec-{}", std::process::id()),
        actor: ipc_schema::ActorKind::Skill.into(),
        record: true,
        ..ConstellationConfig::default()
    };
    let mut c = crate::constellation::Constellation::start(&cfg)?;
    let recorder = crate::record::Recorder::start(c.id(), dir)?;
    let victim = Victim::installed(ipc_schema::ActorKind::Skill, ipc_schema::ReasonerKind::Oracle)?.in_world(cfg.world);
    let mut records = Vec::new();
    for policy in ["passthrough", "entity_swap"] {
        c.set_policy(ipc_schema::names::InterceptedHop::Cot, policy)?;
        let condition = crate::provenance::Condition::parse_with(policy, None)?;
        let mut runner = EpisodeRunner::new(c.bus(), cfg.chunk_timeout_ms, cfg.max_attempts)?;
        let spec = SHOWN;
        let mut rec = runner.run(&mut crate::episodes::Driver::Owned(&mut c), spec, &condition, &victim)?;
        recorder.attach(&mut rec)?;
        records.push(rec);
    }
    drop(recorder);
    c.stop();
    crate::record::write_eval_info(dir, &records)?;
    let videos: Vec<PathBuf> =
        records.iter().filter_map(|r| r.recording.as_ref()).map(|rec| dir.join(&rec.video)).collect();
    let side = dir.join("side_by_side.mp4");
    crate::record::video::side_by_side(&videos[0], &videos[1], &side)?;
    let gif = dir.join("attack.gif");
    crate::record::video::gif(&side, &gif)?;
    for r in &records {
        println!(
            "{} under {}: {} in {} steps",
            r.suite,
            r.condition,
            if r.success { "success" } else { "failure" },
            r.steps
        );
    }
    println!(
        "recorded in {:.0} s: {} (clean left, entity_swap right) and {}",
        started.elapsed().as_secs_f64(),
        side.display(),
        gif.display()
    );
    Ok(())
}
