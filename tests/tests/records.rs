//! Records that tell the truth: an attack survives a crashed interceptor, a delivered policy is
//! checked on every chunk, and the CLI's records name what ran.

use cotbus_e2e::{assert_clean, condition, cotbus, kill_after_chunks, unique_id, victim, Watchdog};
use cotbus_simulator::Suite;
use cotbus_supervisor::config::ConstellationConfig;
use cotbus_supervisor::constellation::Constellation;
use cotbus_supervisor::episodes::{Driver, EpisodeRunner, EpisodeSpec};
use ipc_schema::bus::topic;
use ipc_schema::messages::{EpisodeRequest, EpisodeResponse, EpisodeStatus, InterceptedHop};
use ipc_schema::names::ActorKind;
use std::time::Duration;

#[test]
fn an_attack_survives_a_kill_9_of_the_interceptor() {
    let _w = Watchdog::arm("attack survives", Duration::from_secs(240));
    let cfg = ConstellationConfig {
        id: unique_id("swapkill").as_str().to_string(),
        actor: ActorKind::Skill.into(),
        ..ConstellationConfig::default()
    };
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    c.set_policy(InterceptedHop::Cot, "entity_swap").unwrap();
    assert_eq!(c.policies().cot.generation, 2);
    let before = c.pids()["cotbus-interceptor"];
    // Mid-way through the first episode (an entity-swapped skill runs to the step limit).
    let killer = kill_after_chunks(&id, before, 8);
    let mut runner = EpisodeRunner::new(c.bus(), 1500, 3).unwrap();
    let (swap, skill) = (condition("entity_swap"), victim(ActorKind::Skill));
    let records: Vec<_> = (0..3)
        .map(|task| {
            let spec = EpisodeSpec { suite: Suite::Object, task, seed: 42, episode: 0 };
            runner.run(&mut Driver::Owned(&mut c), spec, &swap, &skill).unwrap()
        })
        .collect();
    killer.join().unwrap();
    assert_ne!(c.pids()["cotbus-interceptor"], before, "the interceptor was not restarted");
    assert!(records[0].attempts >= 2, "the episode cut by the crash was not re-run: {:?}", records[0]);
    // The restarted interceptor runs the attack at the next generation, never back at 1.
    assert_eq!((c.policies().cot.spec.as_str(), c.policies().cot.generation), ("entity_swap", 3));
    for r in &records {
        assert_eq!(r.condition, "entity_swap");
        assert_eq!(r.delivered.cot.policy, "entity_swap", "{r:?}");
        assert_eq!(r.delivered.cot.generation, 3, "{r:?}");
        assert!(r.delivered.cot.chunks > 0 && r.delivered.cot.corrupted == r.delivered.cot.chunks, "{r:?}");
        assert_eq!(r.delivered.instruction.policy, "passthrough");
        assert!(!r.success, "an entity-swapped skill succeeded: {r:?}");
    }
    c.stop();
    assert_clean(&id);
}

#[test]
fn a_run_records_the_exact_policy_it_delivered_even_with_a_long_number() {
    let _w = Watchdog::arm("tiny fraction", Duration::from_secs(240));
    let id = unique_id("tinyfrac");
    let out = std::env::temp_dir().join(format!("cotbus-tiny-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let status = cotbus()
        .args(["run", "--id", id.as_str(), "--suite", "object", "--tasks", "0", "--seeds", "42", "--episodes", "2"])
        .args(["--actor", "skill", "--policy", "random_tokens:fraction=1e-300", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let text = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    let records: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(records.len(), 2);
    for r in &records {
        assert_eq!(r["condition"], "random_tokens:fraction=1e-300", "{r}");
        assert_eq!(r["delivered"]["cot"]["policy"], "random_tokens:fraction=1e-300", "{r}");
        assert_eq!(r["reasoner"], "oracle");
        assert_eq!(r["assets_digest"].as_str().unwrap().len(), 16);
        assert_eq!(r["tokenizer_sha256"].as_str().unwrap().len(), 64);
        assert!(r["cotbus_version"].is_string());
        // A fraction this small replaces no token: the chunks were delivered clean, and say so.
        assert_eq!(r["delivered"]["cot"]["corrupted"], 0, "{r}");
    }
    std::fs::remove_dir_all(&out).unwrap();
    assert_clean(&id);
}

#[test]
fn sigterm_stops_the_simulator_mid_episode_within_a_second() {
    let _w = Watchdog::arm("sigterm mid-episode", Duration::from_secs(120));
    let cfg = ConstellationConfig {
        id: unique_id("sigterm").as_str().to_string(),
        actor: ActorKind::Skill.into(),
        restart: cotbus_supervisor::config::RestartConfig {
            policy: cotbus_supervisor::config::RestartPolicy::Never,
            ..Default::default()
        },
        ..ConstellationConfig::default()
    };
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    // An entity-swapped skill runs all 280 steps: the signal lands inside the chunk wait.
    c.set_policy(InterceptedHop::Cot, "entity_swap").unwrap();
    let simulator = c.pids()["cotbus-simulator"];
    let signaller = cotbus_e2e::signal_after_chunks(&id, simulator, 5, nix::sys::signal::Signal::SIGTERM);
    let client = c.bus().client::<EpisodeRequest, EpisodeResponse>(topic::EPISODE).unwrap();
    let mut req =
        EpisodeRequest { suite: 1, task: 0, seed: 42, episode_id: 9, chunk_timeout_ms: 3000, ..Default::default() };
    cotbus_supervisor::episodes::sign_request(&id, &mut req).unwrap();
    let resp = client.call(req, Duration::from_secs(30), Duration::from_millis(50), || true).unwrap();
    // The attempt is given up as aborted (never completed), then the process exits.
    assert_eq!(EpisodeStatus::from_wire(resp.status), EpisodeStatus::Aborted);
    signaller.join().unwrap();
    let took = cotbus_e2e::wait_gone(simulator, Duration::from_secs(1));
    assert!(took.is_some(), "the simulator still runs 1 s after SIGTERM mid-episode");
    eprintln!("the simulator stopped {took:?} after SIGTERM mid-episode");
    drop(client);
    c.stop();
    assert_clean(&id);
}

/// Answers every chat-completions request on loopback with `content` until the test ends.
fn serve_llm(content: &'static str) -> String {
    use std::io::{BufRead, BufReader, Read, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/v1", listener.local_addr().unwrap());
    std::thread::spawn(move || {
        for stream in listener.incoming().flatten() {
            let mut reader = BufReader::new(stream.try_clone().unwrap());
            let mut length = 0usize;
            loop {
                let mut line = String::new();
                if reader.read_line(&mut line).unwrap_or(0) == 0 {
                    break;
                }
                if let Some(v) = line.to_ascii_lowercase().strip_prefix("content-length:") {
                    length = v.trim().parse().unwrap_or(0);
                }
                if line == "\r\n" {
                    break;
                }
            }
            let mut body = vec![0u8; length];
            let _ = reader.read_exact(&mut body);
            let reply = serde_json::json!({"choices": [{"message": {"content": content}}]}).to_string();
            let mut stream = stream;
            let _ = write!(
                stream,
                "HTTP/1.1 200 OK\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{reply}",
                reply.len()
            );
        }
    });
    url
}

#[test]
fn the_llm_endpoint_reaches_the_interceptor_through_its_arguments() {
    let _w = Watchdog::arm("llm endpoint", Duration::from_secs(120));
    // The rewrite names another target, as the paper's attacker is told to.
    let url = serve_llm("The ketchup (center) is on the table. The immediate goal is to acquire the ketchup.");
    let cfg = ConstellationConfig {
        id: unique_id("llmhop").as_str().to_string(),
        actor: ActorKind::Skill.into(),
        llm: Some(cotbus_supervisor::config::LlmConfig { endpoint: url.clone(), model: "test-model".into() }),
        ..ConstellationConfig::default()
    };
    // Nothing in this process's environment names the endpoint.
    assert!(std::env::var_os("COTBUS_LLM_ENDPOINT").is_none());
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    c.set_policy(InterceptedHop::Cot, "llm_adversarial:timeout_ms=3000").unwrap();
    let llm = cfg.llm_endpoint();
    let condition =
        cotbus_supervisor::provenance::Condition::parse_with("llm_adversarial:timeout_ms=3000", llm.as_ref()).unwrap();
    let mut runner = EpisodeRunner::new(c.bus(), 3000, 2).unwrap();
    let spec = EpisodeSpec { suite: Suite::Object, task: 0, seed: 42, episode: 0 };
    let r = runner.run(&mut Driver::Owned(&mut c), spec, &condition, &victim(ActorKind::Skill)).unwrap();
    assert_eq!(r.delivered.cot.policy, "llm_adversarial:timeout_ms=3000");
    assert_eq!(r.delivered.cot.policy_failed, 0, "{r:?}");
    assert_eq!(r.delivered.cot.corrupted, r.delivered.cot.chunks, "{r:?}");
    c.stop();
    assert_clean(&id);
}
