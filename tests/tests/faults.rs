//! Faults that lose nothing: a campaign whose supervisor is killed leaves no process behind and
//! resumes to the same records, and one whose services are killed at random points (and its
//! supervisor once) ends with the same episodes and report as an uninterrupted run: none lost,
//! none counted twice, none under the wrong condition.

use cotbus_e2e::{cotbus, running, Watchdog};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

/// Two conditions (an attack among them), 24 episodes of the CoT-faithful skill actor.
const PLAN: &str = r#"
name = "faults"
[[run]]
model = "skill"
reasoner = "oracle"
conditions = ["clean", "entity_swap"]
suites = ["object"]
tasks = "0-3"
seeds = [42]
episodes = 3
"#;
const EPISODES: usize = 24;

struct Scratch(PathBuf);

impl Scratch {
    fn new(tag: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("cotbus-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("plan.toml"), PLAN).unwrap();
        Self(dir)
    }
    fn plan(&self) -> PathBuf {
        self.0.join("plan.toml")
    }
    fn out(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn spawn_campaign(plan: &Path, out: &Path) -> Child {
    cotbus().args(["campaign", "--plan"]).arg(plan).arg("--out").arg(out).spawn().unwrap()
}

fn run_campaign(plan: &Path, out: &Path) {
    let status = spawn_campaign(plan, out).wait().unwrap();
    assert!(status.success(), "cotbus campaign into {} failed", out.display());
}

fn records(out: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join("episodes.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// What an episode's record says happened, timings and pids aside, by its key.
fn outcomes(out: &Path) -> BTreeMap<String, String> {
    let mut map = BTreeMap::new();
    for r in records(out) {
        let key = format!(
            "{}/{}/{}/{}/{}/{}/{}/{}",
            r["model"],
            r["reasoner"],
            r["assets_digest"],
            r["condition"],
            r["suite"],
            r["task"],
            r["seed"],
            r["episode"]
        );
        // The generation counts policy changes and restarts, so it differs between two runs of the
        // same episodes; everything else about the delivery must not.
        let hop = |h: &serde_json::Value| {
            format!(
                "{} {} {} {} {} {}",
                h["policy"], h["digest"], h["seed"], h["chunks"], h["corrupted"], h["policy_failed"]
            )
        };
        let outcome = format!(
            "{} {} [{}] [{}]",
            r["success"],
            r["steps"],
            hop(&r["delivered"]["cot"]),
            hop(&r["delivered"]["instruction"])
        );
        assert!(map.insert(key.clone(), outcome).is_none(), "{key} recorded twice");
    }
    map
}

fn report_json(out: &Path) -> String {
    let report = cotbus().arg("report").arg(out).arg("--json").output().unwrap();
    assert!(report.status.success(), "{}", String::from_utf8_lossy(&report.stderr));
    String::from_utf8(report.stdout).unwrap()
}

/// The state files of the constellations `supervisor` runs: (id, service name -> pid, restarts).
fn constellations_of(supervisor: u32) -> Vec<(String, BTreeMap<String, u32>, u32)> {
    let mut found = Vec::new();
    let states = cotbus_supervisor::runtime::root().join("state");
    for entry in std::fs::read_dir(states).into_iter().flatten().flatten() {
        let Ok(text) = std::fs::read_to_string(entry.path().join("state.json")) else { continue };
        let Ok(state) = serde_json::from_str::<serde_json::Value>(&text) else { continue };
        if state["supervisor_pid"].as_u64() == Some(supervisor as u64) {
            let services = state["services"].as_array().cloned().unwrap_or_default();
            let pids = services
                .iter()
                .map(|s| (s["name"].as_str().unwrap_or("").to_string(), s["pid"].as_u64().unwrap_or(0) as u32))
                .collect();
            let restarts = services.iter().map(|s| s["restarts"].as_u64().unwrap_or(0) as u32).sum();
            found.push((state["id"].as_str().unwrap_or("").to_string(), pids, restarts));
        }
    }
    found
}

fn wait_for_records(out: &Path, at_least: usize, campaign: &mut Child) {
    while records(out).len() < at_least {
        assert!(campaign.try_wait().unwrap().is_none(), "the campaign ended before {at_least} episodes");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn sigkill(pid: u32) {
    let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), nix::sys::signal::Signal::SIGKILL);
}

/// Kills the campaign's supervisor; asserts that none of its services outlives it by 2 s.
fn kill_supervisor(campaign: &mut Child) -> Vec<String> {
    let states = constellations_of(campaign.id());
    assert!(!states.is_empty(), "no constellation of the campaign found");
    let services: Vec<u32> = states.iter().flat_map(|(_, pids, _)| pids.values().copied()).collect();
    sigkill(campaign.id());
    campaign.wait().unwrap();
    let killed = Instant::now();
    while services.iter().any(|&p| running(p)) && killed.elapsed() < Duration::from_secs(2) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let alive: Vec<u32> = services.iter().copied().filter(|&p| running(p)).collect();
    assert!(alive.is_empty(), "services {alive:?} outlived their supervisor by 2 s");
    eprintln!("the {} services of the killed supervisor were gone {:?} after it", services.len(), killed.elapsed());
    states.into_iter().map(|(id, _, _)| id).collect()
}

fn assert_nothing_left(ids: &[String]) {
    for id in ids {
        let prefix = format!("iox2_cb_{id}_");
        let left: Vec<String> = std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(&prefix))
            .collect();
        assert!(left.is_empty(), "constellation {id} left {left:?} in /dev/shm");
        assert!(!cotbus_supervisor::runtime::state_path(id).exists(), "constellation {id} left its state folder");
        let root = ipc_schema::bus::ConstellationId::new(id).unwrap().root_dir();
        assert!(!root.exists(), "constellation {id} left iceoryx2 files in {}", root.display());
    }
}

#[test]
fn a_killed_campaign_leaves_no_process_and_resumes_to_the_same_records() {
    let _w = Watchdog::arm("supervisor kill", Duration::from_secs(300));
    let scratch = Scratch::new("supkill");
    let (plan, reference, out) = (scratch.plan(), scratch.out("reference"), scratch.out("killed"));
    run_campaign(&plan, &reference);
    assert_eq!(records(&reference).len(), EPISODES);

    let mut campaign = spawn_campaign(&plan, &out);
    wait_for_records(&out, 6, &mut campaign);
    let ids = kill_supervisor(&mut campaign);
    // A second campaign on the same folder while... none runs now: the rerun takes the lock,
    // removes the dead one's leftovers and runs what is missing.
    run_campaign(&plan, &out);
    assert_nothing_left(&ids);
    assert_same(&outcomes(&out), &outcomes(&reference));
    assert_eq!(report_json(&out), report_json(&reference));
}

/// Asserts two runs recorded the same episodes with the same outcomes, naming the differences.
fn assert_same(got: &BTreeMap<String, String>, want: &BTreeMap<String, String>) {
    let differ: Vec<String> = want
        .iter()
        .filter(|(k, v)| got.get(*k) != Some(*v))
        .map(|(k, v)| format!("{k}: want {v}, got {:?}", got.get(k)))
        .chain(got.keys().filter(|k| !want.contains_key(*k)).map(|k| format!("{k}: not in the reference")))
        .collect();
    assert!(differ.is_empty(), "{} episodes differ:\n{}", differ.len(), differ.join("\n"));
}

#[test]
fn faults_in_every_service_and_the_supervisor_lose_nothing_and_mislabel_nothing() {
    let _w = Watchdog::arm("fault injection", Duration::from_secs(420));
    let scratch = Scratch::new("faults");
    let (plan, reference, out) = (scratch.plan(), scratch.out("reference"), scratch.out("faulted"));
    run_campaign(&plan, &reference);

    // A seeded schedule: after the n-th recorded episode, wait a random 0-150 ms (so the kill
    // lands inside an episode) and SIGKILL the next service in turn; then the supervisor.
    let mut rng: u64 = 0x5eed;
    let mut delay = || {
        rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        Duration::from_millis((rng >> 33) % 150)
    };
    let mut campaign = spawn_campaign(&plan, &out);
    let mut faults = 0;
    for (after, service) in
        [(2, "cotbus-simulator"), (6, "cotbus-reasoner"), (10, "cotbus-interceptor"), (14, "cotbus-actor")]
    {
        wait_for_records(&out, after, &mut campaign);
        std::thread::sleep(delay());
        let states = constellations_of(campaign.id());
        let pid = states.first().and_then(|(_, pids, _)| pids.get(service).copied()).expect("the service's pid");
        sigkill(pid);
        faults += 1;
    }
    wait_for_records(&out, 17, &mut campaign);
    std::thread::sleep(delay());
    // Every service was brought back (its restart counted in the state file) before this kill.
    let restarts = constellations_of(campaign.id()).iter().map(|(_, _, r)| *r).sum::<u32>();
    let ids = kill_supervisor(&mut campaign);
    faults += 1;
    run_campaign(&plan, &out);
    assert_nothing_left(&ids);

    let got = outcomes(&out);
    let want = outcomes(&reference);
    let lost = want.keys().filter(|k| !got.contains_key(*k)).count();
    let mislabelled = records(&out)
        .iter()
        .filter(|r| {
            let expected =
                if r["condition"] == "clean" { "passthrough" } else { r["condition"].as_str().unwrap_or("") };
            r["delivered"]["cot"]["policy"] != expected
                || r["delivered"]["instruction"]["policy"] != "passthrough"
                || (r["condition"] == "entity_swap"
                    && r["delivered"]["cot"]["corrupted"] != r["delivered"]["cot"]["chunks"])
        })
        .count();
    let rerun_attempts: u64 = records(&out).iter().map(|r| r["attempts"].as_u64().unwrap_or(1) - 1).sum();
    let keys: BTreeSet<&String> = got.keys().collect();
    eprintln!(
        "faults injected {faults}, service restarts {restarts}, attempts re-run {rerun_attempts}, episodes {} of \
         {EPISODES}, lost {lost}, double-counted {}, mislabelled {mislabelled}",
        got.len(),
        records(&out).len() - keys.len()
    );
    assert!(restarts >= 3, "the services were not restarted ({restarts})");
    assert_eq!((lost, mislabelled, records(&out).len()), (0, 0, EPISODES));
    assert_same(&got, &want);
    assert_eq!(report_json(&out), report_json(&reference));
}
