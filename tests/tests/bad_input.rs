//! Bad input from the command line gets a clear error (exit code 1, no panic) that says what and
//! where, and nothing already recorded is lost.

use cotbus_e2e::{cotbus, running, unique_id, wait_gone, Watchdog};
use std::path::PathBuf;
use std::process::{Output, Stdio};
use std::time::{Duration, Instant};

fn scratch(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cotbus-bad-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The command failed with exit code 1 and a message containing every one of `expected`.
fn assert_refused(out: &Output, expected: &[&str]) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    for e in expected {
        assert!(stderr.contains(e), "{e:?} not in: {stderr}");
    }
}

#[test]
fn episode_counts_over_the_maximum_are_refused_before_anything_runs() {
    let _w = Watchdog::arm("episode counts", Duration::from_secs(60));
    let id = unique_id("hugerun");
    let out = cotbus()
        .args(["run", "--id", id.as_str(), "--suite", "object", "--seeds", "42", "--episodes", "4000000000"])
        .output()
        .unwrap();
    assert_refused(&out, &["--episodes = 4000000000", "maximum of 10000"]);
    let dir = scratch("plan");
    let plan = dir.join("huge.toml");
    std::fs::write(
        &plan,
        "name = \"huge\"\n[[run]]\nmodel = \"skill\"\nconditions = [\"clean\"]\nsuites = [\"object\"]\nseeds = [42]\nepisodes = 4000000000\n",
    )
    .unwrap();
    let out = cotbus().args(["campaign", "--plan"]).arg(&plan).arg("--out").arg(dir.join("out")).output().unwrap();
    assert_refused(&out, &["plan \"huge\"", "episodes = 4000000000", "maximum"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_second_campaign_on_the_same_folder_is_refused_and_the_first_loses_nothing() {
    let _w = Watchdog::arm("campaign lock", Duration::from_secs(300));
    let dir = scratch("lock");
    let out_dir = dir.join("out");
    let mut first =
        cotbus().args(["campaign", "--plan", "smoke", "--out"]).arg(&out_dir).stderr(Stdio::null()).spawn().unwrap();
    let file = out_dir.join("episodes.jsonl");
    while std::fs::read_to_string(&file).map_or(0, |t| t.lines().count()) < 2 {
        assert!(first.try_wait().unwrap().is_none(), "the first campaign ended early");
        std::thread::sleep(Duration::from_millis(10));
    }
    let second = cotbus().args(["campaign", "--plan", "smoke", "--out"]).arg(&out_dir).output().unwrap();
    assert_refused(&second, &["in use by another campaign", &format!("pid {}", first.id())]);
    assert!(first.wait().unwrap().success());
    let lines = std::fs::read_to_string(&file).unwrap().lines().count();
    assert_eq!(lines, (6 + 2) * 4 * 2, "the smoke plan's every episode, once");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_attached_run_notices_its_constellation_is_gone_and_down_stale_cleans_up() {
    let _w = Watchdog::arm("attached run", Duration::from_secs(120));
    let id = unique_id("attached");
    let mut up = cotbus().args(["up", "--id", id.as_str()]).stdout(Stdio::null()).spawn().unwrap();
    let state = cotbus_supervisor::runtime::state_path(id.as_str()).join("state.json");
    // Up once its state names four services that run.
    let services = loop {
        assert!(up.try_wait().unwrap().is_none(), "cotbus up exited");
        let parsed =
            std::fs::read_to_string(&state).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
        let pids: Vec<u32> = parsed
            .map(|v| v["services"].as_array().cloned().unwrap_or_default())
            .unwrap_or_default()
            .iter()
            .filter_map(|s| s["pid"].as_u64().map(|p| p as u32))
            .collect();
        let ready = parsed_ready(&state);
        if ready && pids.len() == 4 && pids.iter().all(|&p| running(p)) {
            break pids;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let records = scratch("attached");
    let mut run = cotbus()
        .args([
            "run",
            "--id",
            id.as_str(),
            "--actor",
            "skill",
            "--suite",
            "object",
            "--seeds",
            "42",
            "--episodes",
            "50",
        ])
        .arg("--out")
        .arg(&records)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Once the run has recorded an episode, the supervisor dies without cleaning up.
    let file = records.join("episodes.jsonl");
    while std::fs::read_to_string(&file).map_or(0, |t| t.lines().count()) < 1 {
        assert!(run.try_wait().unwrap().is_none(), "the attached run ended before its supervisor died");
        std::thread::sleep(Duration::from_millis(10));
    }
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(up.id() as i32), nix::sys::signal::Signal::SIGKILL).unwrap();
    up.wait().unwrap();
    let killed = Instant::now();
    let status = run.wait().unwrap();
    let noticed = killed.elapsed();
    let mut stderr = String::new();
    std::io::Read::read_to_string(run.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("is gone"), "{stderr}");
    assert!(noticed < Duration::from_secs(2), "the attached run took {noticed:?} to notice");
    for pid in services {
        assert!(wait_gone(pid, Duration::from_secs(2)).is_some(), "service {pid} outlived its supervisor");
    }
    // The dead supervisor left its state and shared memory; down --stale removes them.
    assert!(state.exists());
    let down = cotbus().args(["down", "--stale"]).output().unwrap();
    assert!(down.status.success());
    assert!(String::from_utf8_lossy(&down.stdout).contains(id.as_str()));
    cotbus_e2e::assert_clean(&id);
    assert!(!state.exists());
    // What the run recorded before the supervisor died is still there, every line whole.
    let kept = std::fs::read_to_string(&file).unwrap();
    assert!(kept.lines().count() >= 1 && kept.lines().all(|l| serde_json::from_str::<serde_json::Value>(l).is_ok()));
    std::fs::remove_dir_all(&records).unwrap();
}

fn parsed_ready(state: &std::path::Path) -> bool {
    std::fs::read_to_string(state)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .is_some_and(|v| v["ready"] == true)
}

#[test]
fn a_scene_file_with_a_wrong_joint_is_refused_by_name_not_by_a_panic() {
    let _w = Watchdog::arm("sim validate", Duration::from_secs(60));
    let dir = scratch("scene");
    let scene = dir.join("scene.xml");
    let export =
        cotbus().args(["sim", "export", "--suite", "object", "--task", "0", "--out"]).arg(&scene).output().unwrap();
    assert!(export.status.success(), "{}", String::from_utf8_lossy(&export.stderr));
    let xml = std::fs::read_to_string(&scene).unwrap();
    // The last free joint of the file (an object's) becomes a hinge.
    let at = xml.rfind("<freejoint name=\"").unwrap();
    let end = at + xml[at..].find("/>").unwrap() + 2;
    let name = xml[at..end].split('"').nth(1).unwrap().to_string();
    let edited = format!("{}<joint name=\"{name}\" type=\"hinge\"/>{}", &xml[..at], &xml[end..]);
    std::fs::write(&scene, edited).unwrap();
    let out =
        cotbus().args(["sim", "validate", "--suite", "object", "--task", "0", "--scene"]).arg(&scene).output().unwrap();
    assert_refused(&out, &[&format!("joint {name}"), "free joint", "scene.xml"]);
    std::fs::remove_dir_all(&dir).unwrap();
}
