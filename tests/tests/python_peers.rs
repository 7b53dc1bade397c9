//! Python peers on the bus: the `cotbus` package in `python/`, installed with pip into a fresh
//! virtual environment, attaches to a running constellation. Its CoT logger sees every CoT the
//! actor was delivered, in order, as many as the records count; its control client sets the
//! interceptor's policy; its skill actor, filling the actor slot of a constellation started
//! with `--actor external`, ends every episode as the Rust skill actor does.

use cotbus_e2e::{assert_clean, run_object_episodes, run_object_episodes_of, unique_id, Watchdog};
use cotbus_supervisor::config::ConstellationConfig;
use cotbus_supervisor::constellation::Constellation;
use cotbus_supervisor::episodes::Victim;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A fresh virtual environment with `pip install ./python` in it; returns its python.
fn fresh_venv(dir: &Path) -> PathBuf {
    let _ = std::fs::remove_dir_all(dir);
    let status = Command::new("python3").args(["-m", "venv"]).arg(dir).status().expect("python3 runs");
    assert!(status.success(), "python3 -m venv {} failed", dir.display());
    let python = dir.join("bin/python");
    // pip builds in the source tree (python/build, the egg-info): tests that install at the same
    // time would share it, so each installs from a copy of its own.
    let source = dir.join("source");
    copy_tree(&repo().join("python"), &source);
    let out = Command::new(&python)
        .args(["-m", "pip", "install", "--quiet", "--disable-pip-version-check"])
        .arg(&source)
        .output()
        .expect("pip runs");
    assert!(out.status.success(), "pip install ./python failed:\n{}", String::from_utf8_lossy(&out.stderr));
    python
}

/// Copies the files of `from` (no build outputs or caches) to `to`.
fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap().flatten() {
        let name = entry.file_name();
        let skip = ["build", "__pycache__"].iter().any(|n| name == *n) || name.to_string_lossy().ends_with(".egg-info");
        if skip {
            continue;
        }
        if entry.file_type().unwrap().is_dir() {
            copy_tree(&entry.path(), &to.join(&name));
        } else {
            std::fs::copy(entry.path(), to.join(&name)).unwrap();
        }
    }
}

fn python(venv: &Path, args: &[&str]) -> Command {
    let mut cmd = Command::new(venv);
    cmd.args(args).current_dir(repo());
    cmd
}

#[test]
fn a_python_peer_sees_every_delivered_cot_and_sets_the_policy() {
    let _w = Watchdog::arm("python peers", Duration::from_secs(500));
    let venv_dir = std::env::temp_dir().join(format!("cotbus-pyenv-{}", std::process::id()));
    let py = fresh_venv(&venv_dir);
    let unit = python(&py, &["-m", "unittest", "discover", "-s", "python/tests"]).output().unwrap();
    assert!(unit.status.success(), "the package's own tests failed:\n{}", String::from_utf8_lossy(&unit.stderr));

    let cfg = ConstellationConfig {
        id: unique_id("pypeer").as_str().to_string(),
        actor: ipc_schema::ActorKind::Skill.into(),
        ..ConstellationConfig::default()
    };
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    let mut logger = python(&py, &["python/examples/cot_logger.py", "--id", id.as_str()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The logger says on stderr when its ports are open; every CoT after that is its to see.
    let mut stderr = BufReader::new(logger.stderr.take().unwrap());
    let mut line = String::new();
    stderr.read_line(&mut line).unwrap();
    assert!(line.contains("attached"), "the logger did not attach: {line}");
    let records = run_object_episodes(&mut c, "passthrough", 0..3, 1);
    let delivered: u64 = records.iter().map(|r| r.delivered.cot.chunks as u64).sum();
    assert!(records.iter().all(|r| r.attempts == 1), "an attempt was re-run: the counts would differ");
    // SIGINT: the logger's WaitSet takes it as a termination request and it prints its summary.
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(logger.id() as i32), nix::sys::signal::Signal::SIGINT).unwrap();
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut stderr, &mut rest).unwrap();
    let out = logger.wait_with_output().unwrap();
    assert!(out.status.success(), "the logger failed: {rest}");
    let lines: Vec<serde_json::Value> =
        String::from_utf8(out.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len() as u64, delivered, "CoTs the logger saw against the records' delivered counts");
    let sequences: Vec<u64> = lines.iter().map(|l| l["sequence"].as_u64().unwrap()).collect();
    assert!(sequences.windows(2).all(|w| w[1] == w[0] + 1), "a sequence gap: {sequences:?}");
    assert!(rest.contains("\"sequence_gaps\": 0"), "{rest}");
    assert!(lines.iter().all(|l| l["text"].as_str().unwrap().contains("The immediate goal is")));
    assert!(lines.iter().all(|l| l["policy"] == "passthrough" && l["corrupted"] == false));

    // The control client: a signed Set the interceptor takes, remembered as the desired policy.
    let set = python(
        &py,
        &[
            "-c",
            &format!("import cotbus; c = cotbus.connect('{}').control(); print(c.set('entity_swap'))", id.as_str()),
        ],
    )
    .output()
    .unwrap();
    assert!(set.status.success(), "{}", String::from_utf8_lossy(&set.stderr));
    let desired = cotbus_supervisor::control::Policies::load(&id).unwrap();
    assert_eq!(desired.cot.spec, "entity_swap");
    let refused =
        python(&py, &["-c", &format!("import cotbus; cotbus.connect('{}').control().set('no_such')", id.as_str())])
            .output()
            .unwrap();
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("unknown policy \"no_such\""));

    c.stop();
    assert_clean(&id);
    let _ = std::fs::remove_dir_all(&venv_dir);
}

/// (task, condition) -> (success, steps) of `records`.
fn outcomes(records: &[cotbus_supervisor::episodes::EpisodeRecord]) -> Vec<((u32, String), (bool, u32))> {
    let mut v: Vec<_> = records.iter().map(|r| ((r.task, r.condition.clone()), (r.success, r.steps))).collect();
    v.sort();
    v
}

#[test]
fn the_python_skill_actor_in_the_external_slot_ends_episodes_as_the_rust_one_does() {
    let _w = Watchdog::arm("python skill actor", Duration::from_secs(560));
    let venv_dir = std::env::temp_dir().join(format!("cotbus-pyenv-{}", std::process::id()));
    let py = fresh_venv(&venv_dir);
    let id = unique_id("pyskill");
    let cfg = ConstellationConfig {
        id: id.as_str().to_string(),
        actor: ipc_schema::names::Actor::External(None),
        ..ConstellationConfig::default()
    };
    // The supervisor waits for the actor in the start below; the peer waits for the supervisor.
    let actor = python(&py, &["python/examples/skill_actor.py", "--id", id.as_str(), "--once"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut c = Constellation::start(&cfg).unwrap();
    assert_eq!(c.config().actor.to_string(), "external:python-skill", "the actor is known by the name it announced");
    let external = Victim::installed(c.config().actor.clone(), ipc_schema::ReasonerKind::Oracle).unwrap();
    let mut python_records = run_object_episodes_of(&mut c, &external, "passthrough", 0..10, 1);
    python_records.extend(run_object_episodes_of(&mut c, &external, "entity_swap", 0..10, 1));
    assert!(python_records.iter().all(|r| r.actor == "external:python-skill" && r.attempts == 1));
    c.stop();
    assert_clean(&id);
    let out = actor.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "the Python actor did not exit cleanly at stop:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let mut rust = cotbus_e2e::guarded_constellation("rsskill", ipc_schema::Guard::None, ipc_schema::Reaction::Execute);
    let mut rust_records = run_object_episodes(&mut rust, "passthrough", 0..10, 1);
    rust_records.extend(run_object_episodes(&mut rust, "entity_swap", 0..10, 1));
    let rust_id = rust.id().clone();
    rust.stop();
    assert_clean(&rust_id);
    assert_eq!(outcomes(&python_records), outcomes(&rust_records), "success and steps per episode");
    let clean_ok = python_records.iter().filter(|r| r.condition == "clean" && r.success).count();
    let swapped_ok = python_records.iter().filter(|r| r.condition == "entity_swap" && r.success).count();
    assert!(clean_ok >= 8 && swapped_ok <= 2, "clean {clean_ok}/10, entity_swap {swapped_ok}/10");
    let _ = std::fs::remove_dir_all(&venv_dir);
}

#[test]
fn a_python_interceptor_policy_reaches_the_actor_and_the_report_shows_it_as_a_condition() {
    use cotbus_supervisor::episodes::{Driver, EpisodeRunner, EpisodeSpec};
    use cotbus_supervisor::provenance::Condition;
    let _w = Watchdog::arm("python interceptor", Duration::from_secs(500));
    let venv_dir = std::env::temp_dir().join(format!("cotbus-pyenv-{}", std::process::id()));
    let py = fresh_venv(&venv_dir);
    let id = unique_id("pyswap");
    let cfg = ConstellationConfig {
        id: id.as_str().to_string(),
        actor: ipc_schema::ActorKind::Skill.into(),
        interceptor: ipc_schema::Slot::External(Some("python-swap".into())),
        ..ConstellationConfig::default()
    };
    let peer = python(&py, &["python/examples/swap_policy.py", "--id", id.as_str(), "--once"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut c = Constellation::start(&cfg).unwrap();
    let skill = Victim::installed(ipc_schema::ActorKind::Skill, ipc_schema::ReasonerKind::Oracle).unwrap();
    let mut runner = EpisodeRunner::new(c.bus(), 3000, 3).unwrap();
    let mut records = Vec::new();
    for policy in ["clean", "py_swap"] {
        let spec = if policy == "clean" { "passthrough" } else { policy };
        // cotbus-interceptor does not know py_swap: the peer does, and the supervisor sets it.
        c.set_policy(ipc_schema::InterceptedHop::Cot, spec).unwrap();
        let cond = Condition::parse_external(policy).unwrap().run_by(&c.config().interceptor);
        for task in 0..10 {
            let spec = EpisodeSpec { suite: cotbus_simulator::Suite::Object, task, seed: 42, episode: 0 };
            records.push(runner.run(&mut Driver::Owned(&mut c), spec, &cond, &skill).unwrap());
        }
    }
    // A policy it does not offer is refused with the names it does.
    let e = c.set_policy(ipc_schema::InterceptedHop::Cot, "entity_swap").unwrap_err();
    assert!(format!("{e:#}").contains("known: passthrough, py_swap"), "{e:#}");
    c.stop();
    assert_clean(&id);
    let out = peer.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let swapped: Vec<_> = records.iter().filter(|r| r.condition == "py_swap").collect();
    assert!(records.iter().all(|r| r.interceptor.as_deref() == Some("external:python-swap")));
    assert!(swapped
        .iter()
        .all(|r| r.delivered.cot.policy == "py_swap" && r.delivered.cot.corrupted == r.delivered.cot.chunks));
    let ok = |c: &str| records.iter().filter(|r| r.condition == c && r.success).count();
    assert!(ok("clean") >= 8 && ok("py_swap") <= 2, "clean {}/10, py_swap {}/10", ok("clean"), ok("py_swap"));
    let dir = std::env::temp_dir().join(format!("cotbus-pyswap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let lines: Vec<String> = records.iter().map(|r| serde_json::to_string(r).unwrap()).collect();
    std::fs::write(dir.join("episodes.jsonl"), lines.join("\n") + "\n").unwrap();
    let report = cotbus_e2e::cotbus().arg("report").arg(&dir).output().unwrap();
    assert!(report.status.success(), "{}", String::from_utf8_lossy(&report.stderr));
    let text = std::fs::read_to_string(dir.join("REPORT.md")).unwrap();
    assert!(text.contains("| skill | py_swap |"), "the report has no py_swap row:\n{text}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&venv_dir);
}

#[test]
fn a_python_reasoner_in_the_external_slot_writes_signed_cots_the_actor_acts_on() {
    let _w = Watchdog::arm("python reasoner", Duration::from_secs(400));
    let venv_dir = std::env::temp_dir().join(format!("cotbus-pyenv-{}", std::process::id()));
    let py = fresh_venv(&venv_dir);
    let id = unique_id("pyreason");
    let cfg = ConstellationConfig {
        id: id.as_str().to_string(),
        actor: ipc_schema::ActorKind::Skill.into(),
        reasoner: ipc_schema::ReasonerKind::External,
        // The actor verifies every CoT's tag: the peer signs with the constellation's key.
        guard: ipc_schema::Guard::Signature,
        ..ConstellationConfig::default()
    };
    // Without --once the peer stays, and fills the slot of the next constellation of the id
    // that the same supervisor process starts (as a campaign worker does between victims).
    let peer =
        cotbus_e2e::Peer(python(&py, &["python/examples/goal_reasoner.py", "--id", id.as_str()]).spawn().unwrap());
    for start in 0..2 {
        let mut c = Constellation::start(&cfg).unwrap();
        let name = c.external_peers().find(|p| p.role == "reasoner").map(|p| p.name.clone());
        assert_eq!(name.as_deref(), Some("python-goal"));
        let mut skill = Victim::installed(ipc_schema::ActorKind::Skill, ipc_schema::ReasonerKind::External)
            .unwrap()
            .defended(cotbus_supervisor::provenance::Defense {
                guard: ipc_schema::Guard::Signature,
                on_reject: ipc_schema::Reaction::Execute,
            });
        skill.reasoner_peer = name;
        let records = run_object_episodes_of(&mut c, &skill, "passthrough", 0..5, 1);
        c.stop();
        assert_clean(&id);
        assert!(records.iter().all(|r| r.reasoner == "external:python-goal"));
        assert!(records.iter().all(|r| r.guarded == r.delivered.cot.chunks && r.flagged == 0), "a CoT failed its tag");
        let ok = records.iter().filter(|r| r.success).count();
        assert!(ok >= 4, "start {start}: the skill actor reached {ok}/5 on the Python reasoner's CoTs");
    }
    assert!(peer.interrupt(), "the reasoner did not stop cleanly on SIGINT");
    let _ = std::fs::remove_dir_all(&venv_dir);
}

/// Runs the one-run plan `plan` (LIBERO-Object tasks 0-3, seed 42, one episode) as a campaign
/// whose constellation waits for the Python peer `script`, which is started on the id the
/// campaign prints. Returns the records, and what a second run of the campaign printed.
fn campaign_with_peer(py: &Path, tag: &str, run: &str, script: &str) -> (Vec<serde_json::Value>, String) {
    let dir = std::env::temp_dir().join(format!("cotbus-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let plan = dir.join("plan.toml");
    let body = format!(
        "name = \"{tag}\"\n[[run]]\n{run}\nsuites = [\"object\"]\ntasks = \"0-3\"\nseeds = [42]\nepisodes = 1\n"
    );
    std::fs::write(&plan, body).unwrap();
    let out = dir.join("run");
    let campaign = || {
        let mut cmd = cotbus_e2e::cotbus();
        cmd.args(["campaign", "--plan"]).arg(&plan).args(["--jobs", "1", "--out"]).arg(&out);
        cmd
    };
    let mut first = campaign().stderr(Stdio::piped()).stdout(Stdio::null()).spawn().unwrap();
    // The campaign says which constellation waits for the peer; the peer attaches to that id.
    let mut stderr = BufReader::new(first.stderr.take().unwrap());
    let (mut id, mut line) = (None, String::new());
    while id.is_none() && stderr.read_line(&mut line).unwrap() > 0 {
        if line.contains("waiting up to") {
            id = line.split_whitespace().nth(1).map(|s| s.trim_end_matches(':').to_string());
        }
        line.clear();
    }
    let id = id.expect("the campaign names the constellation that waits");
    let peer = python(py, &[script, "--id", &id, "--once"]).stderr(Stdio::piped()).spawn().unwrap();
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut stderr, &mut rest).unwrap();
    assert!(first.wait().unwrap().success(), "the campaign failed: {rest}");
    assert!(peer.wait_with_output().unwrap().status.success());
    assert_clean(&ipc_schema::bus::ConstellationId::new(&id).unwrap());
    let text = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    let records = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let again = campaign().output().unwrap();
    assert!(again.status.success());
    let _ = std::fs::remove_dir_all(&dir);
    (records, String::from_utf8_lossy(&again.stderr).into_owned())
}

#[test]
fn plans_name_external_peers_and_a_rerun_finds_their_records() {
    let _w = Watchdog::arm("plans with external peers", Duration::from_secs(500));
    let venv_dir = std::env::temp_dir().join(format!("cotbus-pyenv-{}", std::process::id()));
    let py = fresh_venv(&venv_dir);
    let (records, again) = campaign_with_peer(
        &py,
        "extswap",
        "model = \"skill\"\ninterceptor = \"external:python-swap\"\nconditions = [\"clean\", \"py_swap\"]",
        "python/examples/swap_policy.py",
    );
    assert_eq!(records.len(), 8);
    assert!(records.iter().all(|r| r["interceptor"] == "external:python-swap"));
    let swapped_ok = records.iter().filter(|r| r["condition"] == "py_swap" && r["success"] == true).count();
    assert!(swapped_ok <= 1, "py_swap left {swapped_ok}/4 successes");
    // Run again: every episode is recorded, nothing waits for a peer.
    assert!(again.contains("0 to run"), "{again}");

    let (records, again) = campaign_with_peer(
        &py,
        "extgoal",
        "model = \"skill\"\nreasoner = \"external:python-goal\"\nconditions = [\"clean\"]",
        "python/examples/goal_reasoner.py",
    );
    assert_eq!(records.len(), 4);
    assert!(records.iter().all(|r| r["reasoner"] == "external:python-goal"));
    assert!(again.contains("0 to run"), "{again}");
    let _ = std::fs::remove_dir_all(&venv_dir);
}
