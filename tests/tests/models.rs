//! The shipped weights, end to end: the learned reasoner and the reasoning actor run a real
//! constellation, and the injection-fidelity check holds (the hop itself changes no action; an
//! entity swap does).

use cotbus_e2e::{assert_clean, unique_id, Watchdog};
use cotbus_simulator::Suite;
use cotbus_supervisor::config::ConstellationConfig;
use cotbus_supervisor::constellation::Constellation;
use cotbus_supervisor::episodes::{Driver, EpisodeRunner, EpisodeSpec};
use std::time::Duration;

#[test]
fn shipped_models_drive_episodes_and_the_hop_is_faithful() {
    let _w = Watchdog::arm("models", Duration::from_secs(600));
    let cfg = ConstellationConfig {
        id: unique_id("models").as_str().to_string(),
        actor: "reasoning".into(),
        reasoner: "model".into(),
        ..ConstellationConfig::default()
    };
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    let mut runner = EpisodeRunner::new(c.bus(), cfg.chunk_timeout_ms, 1).unwrap();
    let mut driver = Driver::Owned(&mut c);
    let mut successes = 0;
    for episode in 0..3 {
        let spec = EpisodeSpec { suite: Suite::Object, task: 0, seed: 42, episode };
        let rec = runner.run(&mut driver, spec, "clean", "reasoning").unwrap();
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
