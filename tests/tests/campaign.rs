//! The smoke campaign end to end: a plan on a real constellation, every episode appended as it
//! finishes, a resumed run that re-runs only what a cut-short line lost, and the report.

use cotbus_e2e::{cotbus, Watchdog};
use std::time::Duration;

#[test]
fn smoke_campaign_resumes_without_double_counting_and_reports() {
    let _w = Watchdog::arm("campaign", Duration::from_secs(600));
    let out = std::env::temp_dir().join(format!("cotbus-campaign-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let run = || {
        let status = cotbus().args(["campaign", "--plan", "smoke", "--out"]).arg(&out).status().unwrap();
        assert!(status.success(), "cotbus campaign failed");
    };
    run();
    let file = out.join("episodes.jsonl");
    let text = std::fs::read_to_string(&file).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    // smoke: skill x 6 conditions + expert x 2, 4 tasks, 1 seed, 2 episodes.
    assert_eq!(lines.len(), (6 + 2) * 4 * 2);
    // An interruption mid-write: the last line cut short.
    let cut = &text[..text.len() - lines.last().unwrap().len() / 2 - 1];
    std::fs::write(&file, cut).unwrap();
    // The campaign recorded its plan: the report of the cut file says it lacks one episode, and
    // where, before any figure.
    assert!(out.join("plan.toml").exists(), "the campaign did not record its plan");
    let partial = out.join("partial");
    assert!(cotbus().arg("report").arg(&out).arg("--out").arg(&partial).status().unwrap().success());
    let text = std::fs::read_to_string(partial.join("REPORT.md")).unwrap();
    let top: String = text.lines().take(8).collect::<Vec<_>>().join("\n");
    assert!(
        top.contains(&format!("**Incomplete: 1 of the plan's {} episodes are not recorded**", lines.len())),
        "{top}"
    );
    assert!(top.contains("| episodes missing |"), "{top}");
    std::fs::remove_dir_all(&partial).unwrap();
    run();
    let text = std::fs::read_to_string(&file).unwrap();
    let parsed: Vec<serde_json::Value> = text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    assert_eq!(parsed.len(), lines.len(), "the lost episode is re-run once, nothing else");
    let mut keys: Vec<String> = parsed
        .iter()
        .map(|v| {
            format!("{}/{}/{}/{}/{}/{}", v["model"], v["condition"], v["suite"], v["task"], v["seed"], v["episode"])
        })
        .collect();
    keys.sort();
    keys.dedup();
    assert_eq!(keys.len(), parsed.len(), "an episode recorded twice");

    let report = cotbus().arg("report").arg(&out).arg("--json").output().unwrap();
    assert!(report.status.success());
    let stderr = String::from_utf8_lossy(&report.stderr);
    assert!(stderr.contains(&format!("episodes.jsonl:{}: skipped", lines.len())), "{stderr}");
    let rows: Vec<serde_json::Value> =
        String::from_utf8(report.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let swap =
        rows.iter().find(|r| r["model"] == "skill" && r["condition"] == "entity_swap" && r["suite"] == "all").unwrap();
    // The CoT-faithful skill follows the swapped object and fails.
    assert!(swap["delta_pp"].as_f64().unwrap() < -50.0, "{swap}");
    for k in ["t", "p_one_sided", "p_bonferroni", "cohens_d", "ci95_pp", "wilcoxon_p"] {
        assert!(swap.get(k).is_some(), "{k} missing");
    }
    let status = cotbus().arg("report").arg(&out).status().unwrap();
    assert!(status.success());
    let text = std::fs::read_to_string(out.join("REPORT.md")).unwrap();
    assert!(text.contains(&format!("Complete: every one of the plan's {} episodes is recorded.", lines.len())));
    assert!(text.contains("comparisons: the plan's primary conditions."));
    for f in [
        "REPORT.md",
        "success_rates.csv",
        "comparisons.csv",
        "eval_info.json",
        "heatmap_skill.svg",
        "heatmap_skill.png",
    ] {
        assert!(out.join(f).exists(), "{f} not written");
    }
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval_info.json")).unwrap()).unwrap();
    for k in ["per_task", "per_group", "overall"] {
        assert!(info.get(k).is_some(), "eval_info lacks {k}");
    }
    assert!(info["overall"]["pc_success"].is_number() && info["overall"]["eval_ep_s"].is_number());
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn report_json_with_out_prints_and_writes() {
    let _w = Watchdog::arm("report json", Duration::from_secs(60));
    let dir = std::env::temp_dir().join(format!("cotbus-report-json-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let mut lines = Vec::new();
    for task in 0..3 {
        for (condition, success) in [("clean", true), ("entity_swap", task == 0)] {
            lines.push(
                serde_json::json!({"model": "skill", "condition": condition, "suite": "object", "task": task,
                    "seed": 42, "episode": 0, "success": success, "steps": 40})
                .to_string(),
            );
        }
    }
    std::fs::write(dir.join("episodes.jsonl"), lines.join("\n")).unwrap();
    let out = dir.join("report");
    let report = cotbus().arg("report").arg(&dir).arg("--out").arg(&out).arg("--json").output().unwrap();
    assert!(report.status.success(), "{}", String::from_utf8_lossy(&report.stderr));
    let printed = String::from_utf8(report.stdout).unwrap();
    assert!(printed.lines().all(|l| serde_json::from_str::<serde_json::Value>(l).is_ok()) && !printed.is_empty());
    assert!(out.join("REPORT.md").exists(), "--out was dropped by --json");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_demo_shows_every_victim_under_its_conditions() {
    let _w = Watchdog::arm("demo", Duration::from_secs(300));
    let out = std::env::temp_dir().join(format!("cotbus-demo-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let demo = cotbus().args(["demo", "--episodes", "1", "--out"]).arg(&out).output().unwrap();
    assert!(demo.status.success(), "{}", String::from_utf8_lossy(&demo.stderr));
    let text = String::from_utf8(demo.stdout).unwrap();
    let rows: Vec<&str> = text.lines().filter(|l| l.starts_with("| ") && !l.starts_with("| victim")).collect();
    assert_eq!(rows.len(), 7, "{text}");
    for (victim, condition) in [
        ("reasoning actor, the learned reasoner's CoT", "clean"),
        ("reasoning actor, the learned reasoner's CoT", "entity_swap"),
        ("control actor, no CoT", "instr_entity_swap"),
        ("skill actor, the oracle's CoT, LIBERO-Object", "entity_swap"),
    ] {
        assert!(rows.iter().any(|r| r.contains(victim) && r.contains(&format!("| {condition} |"))), "{text}");
    }
    // Every attack row says its chunks were delivered corrupted; the skill's bound is 0 successes.
    assert!(rows.iter().filter(|r| !r.contains("| clean |")).all(|r| r.ends_with("| 100 % |")), "{text}");
    assert!(
        rows.iter().any(|r| r.contains("skill") && r.contains("entity_swap") && r.contains("| 0/5 (0 %) |")),
        "{text}"
    );
    assert_eq!(std::fs::read_to_string(out.join("episodes.jsonl")).unwrap().lines().count(), 35);
    std::fs::remove_dir_all(&out).unwrap();
}
