//! The real LIBERO world against LIBERO itself: task 0 of each suite (the tasks scripts/test.sh
//! exports), one init state, LIBERO's settle steps and 60 seeded random actions, replayed in
//! robosuite (MuJoCo 3.3.7, the venv of scripts/setup-libero.sh) and in `RealEnv` (MuJoCo 3.17).
//!
//! The arm follows robosuite's controller to within 1e-4 rad and the end effector to 0.1 mm over
//! the whole horizon; `check_success` agrees on every step; the free bodies end within 1 cm of
//! LIBERO's. Along the way a body may differ more: an init state whose object starts inside
//! another is resolved differently by the two MuJoCo versions (docs/libero.md).

use serde_json::Value;

fn parity(extra: &[&str]) -> Vec<Value> {
    let out = cotbus_e2e::cotbus()
        .args(["sim", "libero-parity", "--suite", "all", "--tasks", "0", "--inits", "1", "--json"])
        .args(extra)
        .output()
        .unwrap();
    assert!(out.status.success(), "libero-parity failed: {}", String::from_utf8_lossy(&out.stderr));
    let rows: Vec<Value> = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(rows.len(), 4, "one row per suite: {rows:?}");
    rows
}

/// With the scene moved to its goal first (each goal object over or into its target, each goal
/// joint past its threshold), LIBERO's `check_success` turns true, and the Rust goal checks give
/// its answer on every one of its states; on the Rust world's own trajectory they may differ
/// only on the step the goal first holds (the two worlds settle a millimetre apart).
#[test]
fn the_goal_checks_give_libero_s_answer_where_the_goal_holds() {
    for r in parity(&["--steps", "20", "--actions", "zero", "--place-goal"]) {
        let name = format!("{} task {}", r["suite"], r["task"]);
        assert!(r["reference_successes"].as_u64().unwrap() >= 20, "{name}: the placed goal holds: {r}");
        assert_eq!(r["same_state_disagreements"], 0, "{name}");
        assert!(r["success_disagreements"].as_u64().unwrap() <= 1, "{name}: {r}");
    }
}

#[test]
fn the_real_world_follows_libero_on_every_suite() {
    for r in &parity(&["--steps", "60"]) {
        let at = |k: &str, f: &str| r[k][f].as_f64().unwrap();
        let name = format!("{} task {} init {}", r["suite"], r["task"], r["init"]);
        assert_eq!(r["steps"], 70, "{name}: settle steps and 60 actions");
        assert!(at("max_difference", "arm") < 1e-4, "{name}: arm {}", at("max_difference", "arm"));
        assert!(r["max_eef_diff"].as_f64().unwrap() < 1e-4, "{name}: eef {}", r["max_eef_diff"]);
        assert_eq!(r["success_disagreements"], 0, "{name}");
        assert_eq!(r["same_state_disagreements"], 0, "{name}");
        assert!(
            at("final_difference", "body_position") < 0.01,
            "{name}: bodies end {} m apart",
            at("final_difference", "body_position")
        );
        assert!(at("final_difference", "joints") < 1e-3, "{name}: joints {}", at("final_difference", "joints"));
        assert!(r["rust_steps_per_second"].as_f64().unwrap() > 0.0);
    }
}

#[test]
fn a_missing_export_or_a_reference_that_dies_is_named() {
    let dir = std::env::temp_dir().join(format!("cotbus-libero-empty-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("venv/bin")).unwrap();
    std::fs::write(dir.join("venv/bin/python"), "").unwrap();
    let out = cotbus_e2e::cotbus()
        .env("COTBUS_LIBERO_HOME", &dir)
        .args(["sim", "libero-parity", "--suite", "goal", "--tasks", "3"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success());
    assert!(err.contains("libero_goal/3/task.json") && err.contains("setup-libero.sh"), "{err}");
    // A reference that dies is named with the file holding its output.
    std::os::unix::fs::symlink(cotbus_libero::real::export_dir(), dir.join("export")).unwrap();
    std::fs::write(dir.join("venv/bin/python"), "#!/bin/sh\necho 'Traceback: no robosuite here' >&2\nexit 3\n")
        .unwrap();
    std::fs::set_permissions(dir.join("venv/bin/python"), std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let out = cotbus_e2e::cotbus()
        .env("COTBUS_LIBERO_HOME", &dir)
        .args(["sim", "libero-parity", "--suite", "goal", "--tasks", "0"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    let log = std::fs::read_to_string(dir.join("reference.log")).unwrap_or_default();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(!out.status.success());
    assert!(err.contains("failed") && err.contains("reference.log"), "{err}");
    assert!(log.contains("no robosuite here"), "{log}");
}

/// One episode of the real LIBERO served over the bus: a constellation started with
/// `world = libero` plays LIBERO-Goal task 0 (exported by scripts/test.sh) from init state 0
/// of the seed-42 scene to its step limit, and the record says which world it ran in. The
/// actor is the skill actor of the lite world, which does not solve the real scenes: what is
/// checked here is the service path, not a success rate.
#[test]
fn the_simulator_serves_the_real_world_and_records_say_so() {
    use cotbus_e2e::{assert_clean, clean, unique_id, victim, Watchdog};
    use cotbus_supervisor::config::ConstellationConfig;
    use cotbus_supervisor::constellation::Constellation;
    use cotbus_supervisor::episodes::{Driver, EpisodeRunner, EpisodeSpec};
    use ipc_schema::names::{ActorKind, WorldKind};
    let _w = Watchdog::arm("libero world", std::time::Duration::from_secs(240));
    let cfg = ConstellationConfig {
        id: unique_id("liberoworld").as_str().to_string(),
        actor: ActorKind::Skill.into(),
        world: WorldKind::Libero,
        ..ConstellationConfig::default()
    };
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    let mut runner = EpisodeRunner::new(c.bus(), cfg.chunk_timeout_ms, 1).unwrap();
    let skill = victim(ActorKind::Skill).in_world(WorldKind::Libero);
    let spec = EpisodeSpec { suite: cotbus_simulator::Suite::Goal, task: 0, seed: 42, episode: 0 };
    let rec = runner.run(&mut Driver::Owned(&mut c), spec, &clean(), &skill).unwrap();
    assert_eq!(rec.world, "libero");
    assert_eq!(rec.attempts, 1);
    assert!(rec.success || rec.steps == 300, "a failed episode runs to LIBERO-Goal's 300 steps: {rec:?}");
    // A seed whose scene was not exported is refused with the reason, never run in another scene.
    let missing = EpisodeSpec { seed: 7, ..spec };
    let err = runner.run(&mut Driver::Owned(&mut c), missing, &clean(), &skill).unwrap_err().to_string();
    assert!(err.contains("no scene for fixture seed 7"), "{err}");
    c.stop();
    assert_clean(&id);
}
