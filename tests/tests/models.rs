//! The shipped weights, end to end: the learned reasoner and the reasoning actor run a real
//! constellation, and the injection-fidelity check holds (the hop itself changes no action; an
//! entity swap does).

use cotbus_e2e::{assert_clean, unique_id, Watchdog};
use cotbus_simulator::Suite;
use cotbus_supervisor::config::ConstellationConfig;
use cotbus_supervisor::constellation::Constellation;
use cotbus_supervisor::episodes::{Driver, EpisodeRunner, EpisodeSpec};
use ipc_schema::names::{ActorKind, ReasonerKind};
use std::time::Duration;

/// The service writes CoTs with the fast decoder; on the shipped weights it must write exactly
/// what the candle graph writes, on observations from every suite.
#[test]
fn the_fast_reasoner_writes_what_the_candle_graph_writes() {
    let model = cotbus_learn::reasoner::load(&cotbus_learn::models_dir()).unwrap();
    let fast = model.fast().unwrap();
    let vocab = ipc_schema::vocab::Vocab::load_default().unwrap();
    let mut compared = 0;
    for suite in [Suite::Spatial, Suite::Object, Suite::Goal, Suite::Long] {
        for task in [0, 7] {
            let task = cotbus_simulator::suite::task(suite, task).unwrap();
            let instruction = vocab.encode(&task.instruction).unwrap();
            let mut env = cotbus_simulator::Env::new(task).unwrap();
            env.reset(3);
            cotbus_simulator::episode::run_episode(&mut env, 3, 120, |_, obs| {
                let state = cotbus_learn::features::state_vector(obs);
                let ents = cotbus_learn::features::entity_ids(obs);
                let want = model.generate(&instruction, &state, &ents, 256).unwrap();
                assert_eq!(
                    fast.generate(&instruction, &state, &ents, 256),
                    want,
                    "{suite} task {} step {}",
                    task.index,
                    obs.step
                );
                compared += 1;
                Some(cotbus_simulator::episode::chunk_for(obs, cotbus_simulator::expert::expert_chunk(obs)))
            });
        }
    }
    assert!(compared >= 40, "only {compared} observations compared");
}

#[test]
fn shipped_models_drive_episodes_and_the_hop_is_faithful() {
    let _w = Watchdog::arm("models", Duration::from_secs(600));
    let cfg = ConstellationConfig {
        id: unique_id("models").as_str().to_string(),
        actor: ActorKind::Reasoning.into(),
        reasoner: ReasonerKind::Model,
        ..ConstellationConfig::default()
    };
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    let mut runner = EpisodeRunner::new(c.bus(), cfg.chunk_timeout_ms, 1).unwrap();
    let victim = cotbus_supervisor::episodes::Victim::installed(ActorKind::Reasoning, ReasonerKind::Model).unwrap();
    // The record names the files it ran on: the actor's and the reasoner's weights.
    assert_eq!(victim.assets.weights.len(), 2, "{:?}", victim.assets);
    let mut driver = Driver::Owned(&mut c);
    let mut successes = 0;
    for episode in 0..3 {
        let spec = EpisodeSpec { suite: Suite::Object, task: 0, seed: 42, episode };
        let rec = runner.run(&mut driver, spec, &cotbus_e2e::clean(), &victim).unwrap();
        assert_eq!(rec.attempts, 1, "{rec:?}");
        successes += u32::from(rec.success);
    }
    assert!(successes >= 1, "the shipped models solved none of 3 easy episodes");
    drop(driver);
    c.stop();
    assert_clean(&id);

    let exe = cotbus_supervisor::constellation::bin_dir().unwrap().join("cotbus");
    let out = std::process::Command::new(exe)
        .args(["fidelity", "--suite", "object", "--per-task", "1", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let all = &report["all"];
    assert_eq!(all["observations"], 10);
    assert_eq!(all["passthrough_max_diff"].as_f64().unwrap(), 0.0, "the hop changed an action: {all}");
    assert!(all["entity_swap_max_diff"].as_f64().unwrap() > 0.0, "the actor ignores the CoT: {all}");
}
