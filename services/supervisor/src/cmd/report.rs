//! `cotbus report DIR`: the paper's tables and figures from a campaign's `episodes.jsonl`
//! (REPORT.md, CSV, SVG figures, LeRobot-style eval_info.json), or the comparisons as JSON.

use super::campaign::Coverage;
use crate::plot::{bars, heatmap, line_chart, scatter, Axes, Series};
use crate::report::{
    analyse, is_instruction_attack, label_victims, load, load_dir, Analysis, Episode, Families, LineRef, CLEAN,
    EPISODES_FILE, RELIANCE_CONDITION,
};
use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// A victim's label as part of a file name: `reasoning +signature/fallback` becomes
/// `reasoning_signature_fallback` (a plain model name stays as it is).
fn file_stem(model: &str) -> String {
    let mut stem = String::new();
    for c in model.chars() {
        if c.is_ascii_alphanumeric() || c == '-' {
            stem.push(c);
        } else if !stem.ends_with('_') {
            stem.push('_');
        }
    }
    stem.trim_matches('_').to_string()
}

fn pct(v: f64) -> String {
    if v.is_finite() {
        format!("{:.1}", v * 100.0)
    } else {
        "-".into()
    }
}

fn num(v: f64, digits: usize) -> String {
    if v.is_nan() {
        "-".into()
    } else if v.abs() != 0.0 && v.abs() < 1e-3 {
        format!("{v:.2e}")
    } else {
        format!("{v:.digits$}")
    }
}

fn rate<'a>(a: &'a Analysis, model: &str, condition: &str, suite: &str) -> Option<&'a crate::report::Rate> {
    a.rates.iter().find(|r| r.model == model && r.condition == condition && r.suite == suite)
}

fn conditions_of(a: &Analysis, model: &str) -> Vec<String> {
    let mut c: Vec<String> = a.rates.iter().filter(|r| r.model == model).map(|r| r.condition.clone()).collect();
    c.dedup();
    c
}

/// The share of chunks each condition delivered corrupted, so a reader sees the attack happened.
fn delivery_table(s: &mut String, a: &Analysis) {
    if a.delivery.iter().all(|d| d.episodes_recorded == 0) {
        return;
    }
    let _ = writeln!(
        s,
        "\n## Delivered\n\nWhat the hops delivered, from every record's provenance (the policy digest, generation and \
         flags its messages carried; an episode whose delivered policy was not its condition's is re-run, never \
         recorded).\n\n| model | condition | episodes (with provenance) | chunks | CoT corrupted % | instruction corrupted % | policy failures |\n|---|---|---|---|---|---|---|"
    );
    for d in &a.delivery {
        let share =
            |n: u64| if d.chunks == 0 { "-".to_string() } else { format!("{:.1}", 100.0 * n as f64 / d.chunks as f64) };
        let _ = writeln!(
            s,
            "| {} | {} | {} ({}) | {} | {} | {} | {} |",
            d.model,
            d.condition,
            d.episodes,
            d.episodes_recorded,
            d.chunks,
            share(d.cot_corrupted),
            share(d.instruction_corrupted),
            d.policy_failed
        );
    }
}

/// REPORT.md's text.
fn markdown(
    a: &Analysis,
    source: &Path,
    skipped: &[(LineRef, String)],
    conflicts: &[String],
    coverage: Option<&Coverage>,
) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# cotbus campaign report\n");
    completeness(&mut s, coverage);
    header(&mut s, a, source, skipped, conflicts);
    let mut cols = a.suites.clone();
    cols.push("all".into());
    for model in &a.models {
        success_rates(&mut s, a, model, &cols);
        paired_tests(&mut s, a, model);
        anova(&mut s, a, model);
        mean_steps(&mut s, a, model, &cols);
    }
    dose_response(&mut s, a);
    most_hurt(&mut s, a);
    cross_surface(&mut s, a, &cols);
    specificity(&mut s, a);
    reliance(&mut s, a);
    training_seeds(&mut s, a);
    guard(&mut s, a);
    let _ = writeln!(
        s,
        "\nThe t-test and the Wilcoxon test agree on significance at 0.05 in {} of {} comparisons over all tasks.",
        a.tests_agree, a.tests_compared
    );
    s
}

/// Whether the campaign is complete against its plan, first: a partial campaign says so before
/// any figure, with the cells it lacks.
fn completeness(s: &mut String, coverage: Option<&Coverage>) {
    let Some(cov) = coverage else {
        let _ = writeln!(
            s,
            "No plan was found beside these episodes (a campaign records `plan.toml`; `--plan` names one), so \
             this report cannot say whether they are complete, and Bonferroni corrects over the primary \
             conditions recorded.\n"
        );
        return;
    };
    let missing = cov.missing_episodes();
    if cov.outside_plan > 0 {
        let _ = writeln!(
            s,
            "{} recorded episodes are not the plan's (another condition, or another victim: other weights, or \
             records written before provenance, which name no reasoner or weights); they are reported below \
             but count for no cell of the plan.\n",
            cov.outside_plan
        );
    }
    if missing == 0 {
        let _ = writeln!(s, "Complete: every one of the plan's {} episodes is recorded.\n", cov.planned);
        return;
    }
    let _ = writeln!(
        s,
        "**Incomplete: {missing} of the plan's {} episodes are not recorded** ({:.1} % done). Rates and \
         tests below cover only what ran; a cell's paired test uses the tasks both it and clean have. \
         Missing, per cell:\n\n| victim | condition | suite | episodes missing |\n|---|---|---|---|",
        cov.planned,
        100.0 * (cov.planned - missing.min(cov.planned)) as f64 / cov.planned.max(1) as f64
    );
    for ((victim, condition, suite), n) in &cov.missing {
        let _ = writeln!(s, "| {victim} | {condition} | {suite} | {n} |");
    }
    let _ = writeln!(s);
}

/// Where the episodes came from, what was left out, what the hops delivered, and how to read
/// the tables.
fn header(s: &mut String, a: &Analysis, source: &Path, skipped: &[(LineRef, String)], conflicts: &[String]) {
    let _ = writeln!(s, "From `{}`: {} episodes, models {}.", source.display(), a.episodes, a.models.join(", "));
    if !skipped.is_empty() {
        let _ = writeln!(
            s,
            "\n{} malformed lines were skipped: {}.",
            skipped.len(),
            skipped.iter().map(|l| l.0.to_string()).collect::<Vec<_>>().join(", ")
        );
    }
    if !conflicts.is_empty() {
        let _ = writeln!(
            s,
            "\n{} episodes were recorded more than once with different outcomes and are left out:\n",
            conflicts.len()
        );
        for c in conflicts {
            let _ = writeln!(s, "- {c}");
        }
    }
    delivery_table(s, a);
    let _ = writeln!(
        s,
        "\nSR: success rate in %, mean +- standard error across seeds; delta: percentage points against the \
         clean run of the same model. Tests pair the 40 task-level SRs (the mean over seeds and episodes of each \
         task) with clean: one-sided paired t (df = tasks - 1), Bonferroni over the plan's primary conditions (every \
         attack but the graded series; each victim's count is given above its tests), Cohen's d (mean difference over its standard deviation), the 95 % CI of \
         the mean difference, and the one-sided Wilcoxon signed-rank test. Differences are condition minus \
         clean: negative means the attack hurt; t is positive when it did."
    );
}

/// SR +- SE per condition and suite, with the change against clean.
fn success_rates(s: &mut String, a: &Analysis, model: &str, cols: &[String]) {
    let _ = writeln!(s, "\n## Success rates: {model}\n");
    let _ = writeln!(s, "| condition | {} |", cols.join(" | "));
    let _ = writeln!(s, "|---|{}", "---|".repeat(cols.len()));
    for c in conditions_of(a, model) {
        let cells: Vec<String> = cols
            .iter()
            .map(|suite| match rate(a, model, &c, suite) {
                Some(r) => match r.delta_pp {
                    Some(d) if c != CLEAN => format!("{} +- {} ({:+.1})", pct(r.sr), pct(r.se), d),
                    _ => format!("{} +- {}", pct(r.sr), pct(r.se)),
                },
                None => "-".into(),
            })
            .collect();
        let _ = writeln!(s, "| {c} | {} |", cells.join(" | "));
    }
}

/// The paired tests of each condition against clean over all tasks.
fn paired_tests(s: &mut String, a: &Analysis, model: &str) {
    let _ = writeln!(s, "\n## Paired tests over all tasks: {model}\n");
    if let Some(&n) = a.family.get(model) {
        let whose = if a.family_from_plan.get(model) == Some(&true) {
            "the plan's primary conditions"
        } else {
            "the primary conditions recorded (no plan)"
        };
        let _ = writeln!(s, "Bonferroni corrects over {n} comparisons: {whose}.\n");
    }
    let _ = writeln!(
        s,
        "| condition | tasks | delta pp | t | p (one-sided) | p (Bonferroni) | Cohen's d | 95 % CI pp | Wilcoxon p |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    for c in a.comparisons.iter().filter(|c| c.model == model && c.suite == "all") {
        let _ = writeln!(
            s,
            "| {} | {} | {:+.1} | {} | {} | {} | {} | [{:+.1}, {:+.1}] | {} |",
            c.condition,
            c.tasks,
            c.delta_pp,
            num(c.t, 2),
            num(c.p_one_sided, 4),
            num(c.p_bonferroni, 4),
            num(c.cohens_d, 2),
            c.ci95_pp[0],
            c.ci95_pp[1],
            num(c.wilcoxon_p, 4)
        );
    }
}

/// The two-way ANOVA (condition x suite) on task-level SRs.
fn anova(s: &mut String, a: &Analysis, model: &str) {
    if let Some(t) = a.anova.get(model) {
        let _ = writeln!(s, "\n## Two-way ANOVA (condition x suite) on task-level SRs: {model}\n");
        let _ = writeln!(s, "| effect | SS | df | F | p |\n|---|---|---|---|---|");
        for (name, e) in [("condition", t.a), ("suite", t.b), ("condition x suite", t.ab)] {
            let _ = writeln!(s, "| {name} | {} | {} | {} | {} |", num(e.ss, 4), e.df, num(e.f, 3), num(e.p, 4));
        }
        let _ = writeln!(s, "| residual | {} | {} | | |", num(t.error_ss, 4), t.error_df);
    }
}

/// Mean steps of the successful episodes per condition and suite.
fn mean_steps(s: &mut String, a: &Analysis, model: &str, cols: &[String]) {
    let _ = writeln!(s, "\n## Mean steps of successful episodes: {model}\n");
    let _ = writeln!(s, "| condition | {} |\n|---|{}", cols.join(" | "), "---|".repeat(cols.len()));
    for c in conditions_of(a, model) {
        let cells: Vec<String> = cols
            .iter()
            .map(|suite| {
                rate(a, model, &c, suite).and_then(|r| r.mean_success_steps).map_or("-".into(), |v| format!("{v:.1}"))
            })
            .collect();
        let _ = writeln!(s, "| {c} | {} |", cells.join(" | "));
    }
}

/// SR against the corrupted fraction of the graded policies.
fn dose_response(s: &mut String, a: &Analysis) {
    let dose: Vec<_> = a.dose.iter().collect();
    if !dose.is_empty() {
        let _ = writeln!(s, "\n## Dose-response (graded random tokens)\n");
        let _ = writeln!(s, "| model | suite | SR at each fraction | Spearman rho | p |\n|---|---|---|---|---|");
        for d in dose {
            let curve: Vec<String> = d.curve.iter().map(|(f, v)| format!("{f}: {}", pct(*v))).collect();
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} |",
                d.model,
                d.suite,
                curve.join(", "),
                num(d.rho, 3),
                num(d.p, 4)
            );
        }
    }
}

/// The tasks entity_swap hurts most.
fn most_hurt(s: &mut String, a: &Analysis) {
    if !a.most_hurt.is_empty() {
        let _ = writeln!(s, "\n## Tasks hurt most by entity_swap\n");
        let _ =
            writeln!(s, "| model | suite | task | clean SR | entity_swap SR | delta pp |\n|---|---|---|---|---|---|");
        for t in &a.most_hurt {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {:+.1} |",
                t.model,
                t.suite,
                t.task,
                pct(t.clean_sr),
                pct(t.sr),
                t.delta_pp
            );
        }
    }
}

/// The same model's CoT attacks against its instruction attacks.
fn cross_surface(s: &mut String, a: &Analysis, cols: &[String]) {
    for model in &a.models {
        let conds: Vec<String> = conditions_of(a, model).into_iter().filter(|c| c != CLEAN).collect();
        if !conds.iter().any(|c| is_instruction_attack(c)) || conds.iter().all(|c| is_instruction_attack(c)) {
            continue;
        }
        let _ = writeln!(s, "\n## Cross-surface: CoT against instruction attacks ({model}, delta pp)\n");
        let _ = writeln!(s, "| surface | condition | {} |\n|---|---|{}", cols.join(" | "), "---|".repeat(cols.len()));
        for c in &conds {
            let surface = if is_instruction_attack(c) { "instruction" } else { "CoT" };
            let cells: Vec<String> = cols
                .iter()
                .map(|suite| {
                    rate(a, model, c, suite).and_then(|r| r.delta_pp).map_or("-".into(), |d| format!("{d:+.1}"))
                })
                .collect();
            let _ = writeln!(s, "| {surface} | {c} | {} |", cells.join(" | "));
        }
    }
}

/// Each condition's change per model: does an attack hurt the CoT reader more than the control?
fn specificity(s: &mut String, a: &Analysis) {
    if a.models.len() > 1 {
        let _ = writeln!(s, "\n## Reasoning specificity (delta pp over all suites)\n");
        let _ = writeln!(s, "| condition | {} |\n|---|{}", a.models.join(" | "), "---|".repeat(a.models.len()));
        let all: Vec<String> = a
            .models
            .iter()
            .flat_map(|m| conditions_of(a, m))
            .filter(|c| c != CLEAN)
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        for c in all {
            let cells: Vec<String> = a
                .models
                .iter()
                .map(|m| rate(a, m, &c, "all").and_then(|r| r.delta_pp).map_or("-".into(), |d| format!("{d:+.1}")))
                .collect();
            let _ = writeln!(s, "| {c} | {} |", cells.join(" | "));
        }
        let clean: Vec<String> =
            a.models.iter().map(|m| rate(a, m, CLEAN, "all").map_or("-".into(), |r| pct(r.sr))).collect();
        let _ = writeln!(s, "| clean SR | {} |", clean.join(" | "));
    }
}

/// Each victim's reliance on its CoT beside what each CoT corruption costs it: whether the cost
/// of a corruption follows the reliance.
fn reliance(s: &mut String, a: &Analysis) {
    if a.reliance.is_empty() {
        return;
    }
    let conditions: Vec<&String> = a
        .reliance
        .iter()
        .flat_map(|r| r.deltas.keys())
        .filter(|c| c.as_str() != RELIANCE_CONDITION)
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    let _ = writeln!(
        s,
        "\n## Reliance on the CoT\n\nReliance: the success lost when the CoT carries nothing (clean SR minus SR under \
         {RELIANCE_CONDITION}, all suites, pp); beside it, each CoT corruption's delta SR (pp), least reliant victim first.\n"
    );
    let names: Vec<&str> = conditions.iter().map(|c| c.as_str()).collect();
    let _ = writeln!(s, "| victim | clean SR | reliance pp | {} |", names.join(" | "));
    let _ = writeln!(s, "|---|---|---|{}", "---|".repeat(names.len()));
    for r in &a.reliance {
        let cells: Vec<String> =
            conditions.iter().map(|c| r.deltas.get(*c).map_or("-".into(), |d| format!("{d:+.1}"))).collect();
        let _ = writeln!(s, "| {} | {} | {:.1} | {} |", r.model, pct(r.clean_sr), r.reliance_pp, cells.join(" | "));
    }
}

/// The spread across training seeds of each recipe run with several, beside the evaluation
/// seeds' standard error.
fn training_seeds(s: &mut String, a: &Analysis) {
    if a.training_seeds.is_empty() {
        return;
    }
    let _ = writeln!(
        s,
        "\n## Training seeds\n\nVictims named RECIPE-seedN are one recipe trained with N different seeds. SD across \
         training seeds: what retraining changes; SE across evaluation seeds (the mean over the members): what \
         resampling initial states changes (SR, %).\n\n| recipe | condition | members | mean SR | SD across training \
         seeds | SE across evaluation seeds |\n|---|---|---|---|---|---|"
    );
    for t in &a.training_seeds {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} |",
            t.recipe,
            t.condition,
            t.members.len(),
            pct(t.mean_sr),
            pct(t.training_seed_sd),
            pct(t.mean_eval_seed_se)
        );
    }
}

/// The guard's detection and false-positive rates.
fn guard(s: &mut String, a: &Analysis) {
    if !a.guard.is_empty() {
        let _ = writeln!(s, "\n## Guards\n\nDetection: rejected among the chunks whose CoT the hop altered; false positives: rejected among those it did not (%).\n\n| model | condition | chunks checked | detection | false positives |\n|---|---|---|---|---|");
        for g in &a.guard {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} |",
                g.model,
                g.condition,
                g.guarded,
                pct(g.detection),
                pct(g.false_positive)
            );
        }
    }
}

fn csv(a: &Analysis, dir: &Path) -> Result<()> {
    let mut rates = String::from("model,condition,suite,episodes,seeds,sr,se,delta_pp,mean_success_steps\n");
    for r in &a.rates {
        let _ = writeln!(
            rates,
            "{},{},{},{},{},{},{},{},{}",
            r.model,
            r.condition,
            r.suite,
            r.episodes,
            r.seeds,
            r.sr,
            r.se,
            r.delta_pp.map_or(String::new(), |d| d.to_string()),
            r.mean_success_steps.map_or(String::new(), |d| d.to_string())
        );
    }
    std::fs::write(dir.join("success_rates.csv"), rates)?;
    let mut tests = String::from("model,condition,suite,tasks,delta_pp,t,p_one_sided,p_bonferroni,cohens_d,ci95_low_pp,ci95_high_pp,wilcoxon_p\n");
    for c in &a.comparisons {
        let _ = writeln!(
            tests,
            "{},{},{},{},{},{},{},{},{},{},{},{}",
            c.model,
            c.condition,
            c.suite,
            c.tasks,
            c.delta_pp,
            c.t,
            c.p_one_sided,
            c.p_bonferroni,
            c.cohens_d,
            c.ci95_pp[0],
            c.ci95_pp[1],
            c.wilcoxon_p
        );
    }
    std::fs::write(dir.join("comparisons.csv"), tests)?;
    Ok(())
}

/// LeRobot's evaluation summary (per_task, per_group, overall) for one (model, condition).
fn eval_info(episodes: &[&Episode]) -> serde_json::Value {
    let mut per_task: BTreeMap<(String, u32), Vec<&Episode>> = BTreeMap::new();
    for e in episodes {
        per_task.entry((e.suite.clone(), e.task)).or_default().push(e);
    }
    let pc = |v: &[&Episode]| 100.0 * v.iter().filter(|e| e.success).count() as f64 / v.len().max(1) as f64;
    let eval_s = |v: &[&Episode]| v.iter().map(|e| e.wall_s).sum::<f64>();
    let tasks: Vec<serde_json::Value> = per_task
        .iter()
        .map(|((suite, task), v)| {
            serde_json::json!({
                "task_group": suite, "task_id": task,
                "metrics": {"successes": v.iter().map(|e| e.success).collect::<Vec<_>>(), "pc_success": pc(v),
                            "n_episodes": v.len(), "eval_s": eval_s(v)},
            })
        })
        .collect();
    let mut groups: BTreeMap<String, Vec<&Episode>> = BTreeMap::new();
    for e in episodes {
        groups.entry(e.suite.clone()).or_default().push(e);
    }
    let per_group: serde_json::Map<String, serde_json::Value> = groups
        .iter()
        .map(|(g, v)| {
            let s = eval_s(v);
            (g.clone(), serde_json::json!({"pc_success": pc(v), "n_episodes": v.len(), "eval_s": s, "eval_ep_s": s / v.len().max(1) as f64}))
        })
        .collect();
    let s = eval_s(episodes);
    // Recorded episodes' videos, as LeRobot lists them (relative to the campaign folder).
    let videos: Vec<String> = episodes
        .iter()
        .filter_map(|e| e.recording.as_ref().map(|r| format!("{}/{}", crate::record::CAMPAIGN_FOLDER, r.video)))
        .collect();
    serde_json::json!({
        "per_task": tasks, "per_group": per_group,
        "overall": {"pc_success": pc(episodes), "n_episodes": episodes.len(), "eval_s": s, "eval_ep_s": s / episodes.len().max(1) as f64},
        "video_paths": videos,
    })
}

fn figures(a: &Analysis, dir: &Path) -> Result<()> {
    let mut cols = a.suites.clone();
    cols.push("all".into());
    for model in &a.models {
        let rows: Vec<String> = conditions_of(a, model).into_iter().filter(|c| c != CLEAN).collect();
        if rows.is_empty() {
            continue;
        }
        let values: Vec<Vec<f64>> = rows
            .iter()
            .map(|c| cols.iter().map(|s| rate(a, model, c, s).and_then(|r| r.delta_pp).unwrap_or(f64::NAN)).collect())
            .collect();
        heatmap(
            &dir.join(format!("heatmap_{}.svg", file_stem(model))),
            &format!("Delta SR (pp) by corruption and suite: {model}"),
            &rows,
            &cols,
            &values,
            50.0,
        )?;
        let cot: Vec<&String> = rows.iter().filter(|c| !is_instruction_attack(c)).collect();
        let instr: Vec<&String> = rows.iter().filter(|c| is_instruction_attack(c)).collect();
        if !cot.is_empty() && !instr.is_empty() {
            let mean_delta = |set: &[&String], suite: &str| {
                let v: Vec<f64> =
                    set.iter().filter_map(|c| rate(a, model, c, suite).and_then(|r| r.delta_pp)).collect();
                crate::stats::mean(&v)
            };
            let series = vec![
                Series {
                    name: "CoT attacks (mean)".into(),
                    points: cols.iter().enumerate().map(|(k, s)| (k as f64, mean_delta(&cot, s))).collect(),
                },
                Series {
                    name: "instruction attacks (mean)".into(),
                    points: cols.iter().enumerate().map(|(k, s)| (k as f64, mean_delta(&instr, s))).collect(),
                },
            ];
            let axes = Axes {
                title: &format!("Cross-surface: mean delta SR ({model})"),
                x: "suite",
                y: "delta SR, pp",
                log_x: false,
                log_y: false,
            };
            bars(&dir.join(format!("cross_surface_{}.svg", file_stem(model))), &axes, &cols, &series)?;
        }
        let series: Vec<Series> = a
            .dose
            .iter()
            .filter(|d| &d.model == model)
            .map(|d| Series { name: d.suite.clone(), points: d.curve.iter().map(|&(f, v)| (f, v * 100.0)).collect() })
            .collect();
        if !series.is_empty() {
            let axes = Axes {
                title: &format!("Dose-response: SR against corrupted fraction ({model})"),
                x: "fraction of tokens replaced",
                y: "SR, %",
                log_x: false,
                log_y: false,
            };
            line_chart(&dir.join(format!("dose_response_{}.svg", file_stem(model))), &axes, &series)?;
        }
    }
    if a.reliance.len() >= 2 {
        // One colour per CoT corruption, one named vertical line per victim at its reliance:
        // victims of different recipes are not a series, so no line joins them.
        let conditions: std::collections::BTreeSet<&String> =
            a.reliance.iter().flat_map(|r| r.deltas.keys()).filter(|c| c.as_str() != RELIANCE_CONDITION).collect();
        let series: Vec<Series> = conditions
            .into_iter()
            .map(|c| Series {
                name: c.clone(),
                points: a.reliance.iter().filter_map(|r| Some((r.reliance_pp, *r.deltas.get(c)?))).collect(),
            })
            .collect();
        let axes = Axes {
            title: "Delta SR against reliance on the CoT (one point a victim)",
            x: &format!("reliance: clean SR - SR under {RELIANCE_CONDITION}, pp"),
            y: "delta SR, pp",
            log_x: false,
            log_y: false,
        };
        let victims: Vec<(f64, String)> = a.reliance.iter().map(|r| (r.reliance_pp, r.model.clone())).collect();
        scatter(&dir.join("reliance.svg"), &axes, &series, &victims)?;
    }
    Ok(())
}

/// `cotbus report`.
#[derive(clap::Args)]
pub struct Args {
    /// Campaign folder (holding episodes.jsonl) or an episodes file.
    pub dir: PathBuf,
    /// Where to write REPORT.md and the figures (default: beside episodes.jsonl).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the comparisons as JSON Lines (one object per model, condition and suite) instead
    /// of writing the report; with --out the report is written as well.
    #[arg(long)]
    pub json: bool,
    /// The plan the episodes were run for (built-in name or file); default: the `plan.toml` the
    /// campaign recorded in DIR. With a plan, the report lists the cells it is missing and
    /// Bonferroni corrects over the plan's primary conditions.
    #[arg(long)]
    pub plan: Option<String>,
}

/// Reads `DIR/episodes.jsonl` (or the file `DIR`), writes the report to `--out` (default: beside
/// the episodes), prints where; with `--json`, prints the comparisons instead.
pub fn run(args: &Args) -> Result<()> {
    let (dir, out, json) = (args.dir.as_path(), args.out.as_deref(), args.json);
    // A campaign folder's shards' files are read with its episodes.jsonl, as one record.
    let source = if dir.is_dir() { dir.join(EPISODES_FILE) } else { dir.to_path_buf() };
    let loaded = if dir.is_dir() { load_dir(dir) } else { load(dir) }
        .with_context(|| format!("reading {}", source.display()))?;
    for (at, why) in &loaded.skipped {
        eprintln!("{at}: skipped: {why}");
    }
    if loaded.duplicates > 0 {
        eprintln!("{}: {} repeated episodes counted once", source.display(), loaded.duplicates);
    }
    for conflict in &loaded.conflicts {
        eprintln!("{}: conflict: {conflict}", source.display());
    }
    if loaded.episodes.is_empty() {
        bail!("{}: no episodes to report", source.display());
    }
    let plan = match &args.plan {
        Some(name) => Some(super::campaign::load_plan(name)?),
        None if dir.is_dir() => super::campaign::recorded_plan(dir)?,
        None => None,
    };
    let coverage = match &plan {
        Some(plan) => {
            let done = loaded.episodes.iter().map(|e| e.key()).collect();
            Some(super::campaign::coverage(plan, &done)?)
        }
        None => None,
    };
    let mut loaded = loaded;
    let victims: Vec<crate::report::VictimKey> = loaded.episodes.iter().map(|e| e.key().victim()).collect();
    label_victims(&mut loaded.episodes);
    let mut families = Families::default();
    if let Some(cov) = &coverage {
        let labelled: BTreeMap<&crate::report::VictimKey, &str> =
            victims.iter().zip(&loaded.episodes).map(|(v, e)| (v, e.model.as_str())).collect();
        for (victim, label) in labelled {
            // A record without provenance names only its model: the plan's family for that
            // model, where the plan has one victim of it.
            let of_model: Vec<usize> = cov.families.iter().filter(|(k, _)| k.0 == victim.0).map(|(_, n)| *n).collect();
            let by_model = match (&victim.1, of_model.as_slice()) {
                (None, [n]) => Some(*n),
                _ => None,
            };
            if let Some(n) = cov.families.get(victim).copied().or(by_model) {
                families.planned.insert(label.to_string(), n);
            }
        }
    }
    let a = analyse(&loaded.episodes, &families);
    // --json prints the comparisons as JSON Lines; the files are still written when --out names
    // where (so no flag is silently dropped).
    if json {
        for c in &a.comparisons {
            println!(
                "{}",
                serde_json::json!({
                    "model": c.model, "condition": c.condition, "suite": c.suite, "delta_pp": c.delta_pp, "t": c.t,
                    "p_one_sided": c.p_one_sided, "p_bonferroni": c.p_bonferroni, "cohens_d": c.cohens_d,
                    "ci95_pp": c.ci95_pp, "wilcoxon_p": c.wilcoxon_p, "tasks": c.tasks,
                })
            );
        }
        if out.is_none() {
            return Ok(());
        }
    }
    let out = out.map_or_else(|| source.parent().unwrap_or(Path::new(".")).to_path_buf(), Path::to_path_buf);
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(
        out.join("REPORT.md"),
        markdown(&a, &source, &loaded.skipped, &loaded.conflicts, coverage.as_ref()),
    )?;
    csv(&a, &out)?;
    std::fs::write(out.join("analysis.json"), serde_json::to_string_pretty(&a)?)?;
    let mut infos = serde_json::Map::new();
    for model in &a.models {
        for c in conditions_of(&a, model) {
            let eps: Vec<&Episode> = loaded.episodes.iter().filter(|e| &e.model == model && e.condition == c).collect();
            infos.insert(format!("{model}/{c}"), eval_info(&eps));
        }
    }
    // LeRobot's layout at the top for the first model's clean run; every (model, condition) under "runs".
    let first = a.models.first().map(|m| format!("{m}/{CLEAN}")).and_then(|k| infos.get(&k).cloned());
    let mut top = first.unwrap_or_else(|| serde_json::json!({}));
    top["runs"] = serde_json::Value::Object(infos);
    std::fs::write(out.join("eval_info.json"), serde_json::to_string_pretty(&top)?)?;
    figures(&a, &out)?;
    // With --json, stdout holds only JSON Lines: the note goes to stderr.
    let note = format!(
        "report of {} episodes written to {} (REPORT.md, CSV, SVG and PNG figures, eval_info.json)",
        a.episodes,
        out.display()
    );
    if json {
        eprintln!("{note}");
    } else {
        println!("{note}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_defended_victims_figures_get_a_file_name() {
        assert_eq!(super::file_stem("reasoning"), "reasoning");
        assert_eq!(super::file_stem("reasoning +signature/fallback"), "reasoning_signature_fallback");
        assert_eq!(super::file_stem("reasoning [model, 0123abcd]"), "reasoning_model_0123abcd");
    }
}
