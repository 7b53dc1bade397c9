//! Campaigns through Slurm, on the one-node cluster of `scripts/slurm-up.sh` (which
//! `scripts/test.sh` starts): the smoke plan as a job array of two shards, one task cancelled
//! mid-run and the campaign run again, against a local campaign of the same plan.

use cotbus_e2e::{cotbus, Watchdog};
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// (key fields) -> (success, steps) of every line of `file`; panics on a key recorded twice.
fn outcomes(file: &Path) -> BTreeMap<String, (bool, u64)> {
    let mut out = BTreeMap::new();
    for line in std::fs::read_to_string(file).unwrap().lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let key = ["model", "reasoner", "assets_digest", "defense", "condition", "suite", "task", "seed", "episode"]
            .iter()
            .map(|f| v[*f].to_string())
            .collect::<Vec<_>>()
            .join("/");
        let outcome = (v["success"].as_bool().unwrap(), v["steps"].as_u64().unwrap());
        assert!(out.insert(key.clone(), outcome).is_none(), "{key} recorded twice in {}", file.display());
    }
    out
}

fn report_json(dir: &Path) -> Vec<serde_json::Value> {
    let out = cotbus().arg("report").arg(dir).arg("--json").output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

fn lines_in(file: &Path) -> usize {
    std::fs::read_to_string(file).map(|t| t.lines().count()).unwrap_or(0)
}

#[test]
fn a_slurm_campaign_with_a_cancelled_task_merges_to_what_a_local_campaign_records() {
    let _w = Watchdog::arm("slurm campaign", Duration::from_secs(900));
    let sinfo = Command::new("sinfo").args(["-h", "-o", "%t"]).output();
    let state = sinfo.map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string()).unwrap_or_default();
    assert!(
        state == "idle" || state == "mix" || state == "alloc",
        "no Slurm node is up (sinfo: {state:?}); run scripts/slurm-up.sh"
    );
    let root = std::env::temp_dir().join(format!("cotbus-slurm-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (local, sharded) = (root.join("local"), root.join("slurm"));

    let status = cotbus().args(["campaign", "--plan", "smoke", "--jobs", "1", "--out"]).arg(&local).status().unwrap();
    assert!(status.success(), "the local campaign failed");

    let slurm_campaign = || {
        let mut cmd = cotbus();
        cmd.args(["campaign", "--plan", "smoke", "--backend", "slurm", "--shards", "2", "--cpus-per-task", "1"])
            .args(["--poll-s", "1", "--out"])
            .arg(&sharded);
        cmd
    };
    // First run: when shard 1 has recorded two episodes, its task is cancelled.
    let mut first = slurm_campaign().stderr(Stdio::piped()).stdout(Stdio::null()).spawn().unwrap();
    let job_file = sharded.join("slurm/job");
    let shard_1 = sharded.join("episodes.shard-1-of-2.jsonl");
    let started = Instant::now();
    while !(job_file.exists() && lines_in(&shard_1) >= 2) {
        assert!(started.elapsed() < Duration::from_secs(300), "shard 1 recorded nothing in 300 s");
        std::thread::sleep(Duration::from_millis(50));
    }
    let job = std::fs::read_to_string(&job_file).unwrap().trim().to_string();
    let cancel = Command::new("scancel").arg(format!("{job}_1")).status().unwrap();
    assert!(cancel.success(), "scancel {job}_1 failed");
    let mut stderr = String::new();
    for line in BufReader::new(first.stderr.take().unwrap()).lines() {
        stderr += &line.unwrap();
        stderr += "\n";
    }
    assert!(!first.wait().unwrap().success(), "a campaign with a cancelled task said it was done:\n{stderr}");
    assert!(stderr.contains("episodes are left (shard 1:"), "{stderr}");
    let recorded = lines_in(&sharded.join("episodes.jsonl"));
    assert!(recorded > 2 && recorded < 64, "after the cancel the merge holds {recorded} of 64");

    // Run again: only shard 1 is resubmitted, and the merge has every episode once.
    let again = slurm_campaign().output().unwrap();
    let said = String::from_utf8_lossy(&again.stderr);
    assert!(again.status.success(), "the second run failed:\n{said}");
    assert!(said.contains("shards 1 of 2"), "the second run resubmitted more than shard 1:\n{said}");
    assert!(!shard_1.exists() && !sharded.join("episodes.shard-0-of-2.jsonl").exists(), "a shard file was not merged");
    let (a, b) = (outcomes(&local.join("episodes.jsonl")), outcomes(&sharded.join("episodes.jsonl")));
    assert_eq!(a.len(), 64);
    assert_eq!(a, b, "the Slurm campaign's keys or outcomes differ from the local one's");
    assert_eq!(report_json(&local), report_json(&sharded), "the reports' statistics differ");
    assert!(Command::new("squeue").args(["-h", "-j", &job]).output().unwrap().stdout.is_empty());
    let _ = std::fs::remove_dir_all(&root);
}
