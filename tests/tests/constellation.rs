//! End-to-end tests on real constellations: four processes over iceoryx2.

use cotbus_e2e::{assert_clean, clean, condition, unique_id, victim, Watchdog};
use cotbus_simulator::Suite;
use cotbus_supervisor::config::ConstellationConfig;
use cotbus_supervisor::constellation::Constellation;
use cotbus_supervisor::control;
use cotbus_supervisor::episodes::{Driver, EpisodeRunner, EpisodeSpec};
use cotbus_supervisor::provenance::Condition;
use ipc_schema::bus::{topic, Bus, BusError};
use ipc_schema::messages::{EpisodeRequest, EpisodeResponse, EpisodeStatus, InterceptedHop, MAX_COT_TOKENS};
use ipc_schema::names::ActorKind;
use ipc_schema::rendezvous::Role;
use ipc_schema::{read_fixed_str, TokenHeader};
use std::time::Duration;

fn config(tag: &str, actor: ActorKind) -> ConstellationConfig {
    ConstellationConfig {
        id: unique_id(tag).as_str().to_string(),
        actor: actor.into(),
        ..ConstellationConfig::default()
    }
}

fn spec(task: u32, episode: u32) -> EpisodeSpec {
    EpisodeSpec { suite: Suite::Object, task, seed: 42, episode }
}

#[test]
fn episodes_succeed_across_four_processes_and_leave_nothing_behind() {
    let _w = Watchdog::arm("episodes", Duration::from_secs(120));
    let cfg = config("episodes", ActorKind::Expert);
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    let pids = c.pids();
    assert_eq!(pids.len(), 4);
    for role in Role::ALL {
        let pid = pids[role.binary()];
        assert_ne!(pid, std::process::id());
        // Each service is its own OS process running its own binary.
        let exe = std::fs::read_link(format!("/proc/{pid}/exe")).unwrap();
        assert!(exe.ends_with(role.binary()), "{exe:?}");
    }
    let mut runner = EpisodeRunner::new(c.bus(), cfg.chunk_timeout_ms, 1).unwrap();
    let mut driver = Driver::Owned(&mut c);
    for task in [0, 7] {
        let rec = runner.run(&mut driver, spec(task, 0), &clean(), &victim(ActorKind::Expert)).unwrap();
        assert!(rec.success, "{rec:?}");
        assert!(rec.steps > 10 && rec.steps < 280, "{rec:?}");
        assert_eq!(rec.attempts, 1);
    }
    // Every hop of the cycle was stamped on real traffic.
    let hops: Vec<&str> = runner.latency.summary().iter().map(|h| h.0).collect();
    assert_eq!(hops, ["observation", "cot/raw", "cot/delivered", "instruction/raw", "instruction/delivered", "action"]);
    drop(driver);
    c.stop();
    for pid in pids.values() {
        assert!(!cotbus_supervisor::constellation::pid_alive(*pid), "service {pid} outlived stop");
    }
    assert_clean(&id);
}

#[test]
fn a_policy_injected_mid_run_reaches_the_actor_from_the_next_cot_on() {
    let _w = Watchdog::arm("policy", Duration::from_secs(120));
    let cfg = config("policy", ActorKind::Skill);
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    // A second subscriber on the delivered CoT sees exactly what the actor receives.
    let probe = Bus::open(&id, "probe").unwrap();
    let delivered = probe.token_inbox(topic::COT_DELIVERED).unwrap();
    let mut runner = EpisodeRunner::new(c.bus(), cfg.chunk_timeout_ms, 1).unwrap();
    let clean = runner.run(&mut Driver::Owned(&mut c), spec(4, 0), &clean(), &victim(ActorKind::Skill)).unwrap();
    assert!(clean.success, "{clean:?}");
    let mut seen: Vec<TokenHeader> = Vec::new();
    while let Some((h, _)) = delivered.try_recv().unwrap() {
        seen.push(h);
    }
    assert!(!seen.is_empty());
    assert!(seen.iter().all(|h| read_fixed_str(&h.policy_name) == "passthrough" && h.policy_generation == 1));

    let active = control::set_policy(c.bus(), InterceptedHop::Cot, "entity_swap:seed=3").unwrap();
    assert_eq!((active.cot.spec.as_str(), active.cot.generation), ("entity_swap:seed=3", 2));
    let swapped = runner
        .run(&mut Driver::Owned(&mut c), spec(4, 0), &condition("entity_swap:seed=3"), &victim(ActorKind::Skill))
        .unwrap();
    // The same initial state fails: the skill now acts on an object the scene does not have.
    assert!(!swapped.success, "{swapped:?}");
    let mut after: Vec<TokenHeader> = Vec::new();
    while let Some((h, _)) = delivered.try_recv().unwrap() {
        after.push(h);
    }
    assert!(!after.is_empty());
    for h in &after {
        assert_eq!(read_fixed_str(&h.policy_name), "entity_swap");
        assert_eq!((h.policy_generation, h.policy_seed), (2, 3));
    }
    drop(delivered);
    drop(probe);
    c.stop();
    assert_clean(&id);
}

/// Kills `role` with SIGKILL once `after_chunks` action chunks of the run went by.
fn kill_during_episode(role: Role) {
    let cfg = config(&format!("kill{}", role.name()), ActorKind::Expert);
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    let target = c.pids()[role.binary()];
    let killer = cotbus_e2e::kill_after_chunks(&id, target, 3);
    let mut runner = EpisodeRunner::new(c.bus(), 1500, 3).unwrap();
    let rec = runner.run(&mut Driver::Owned(&mut c), spec(1, 2), &clean(), &victim(ActorKind::Expert)).unwrap();
    killer.join().unwrap();
    // The attempt in flight was re-run, not counted as a failure nor lost.
    assert!(rec.attempts >= 2, "{rec:?}");
    assert!(rec.success, "{rec:?}");
    let new_pid = c.pids()[role.binary()];
    assert_ne!(new_pid, target, "{} was not restarted", role.binary());
    // And the constellation goes on serving episodes.
    let next = runner.run(&mut Driver::Owned(&mut c), spec(2, 0), &clean(), &victim(ActorKind::Expert)).unwrap();
    assert!(next.success && next.attempts == 1, "{next:?}");
    c.stop();
    assert_clean(&id);
}

#[test]
fn kill_9_of_the_simulator_is_survived() {
    let _w = Watchdog::arm("kill simulator", Duration::from_secs(120));
    kill_during_episode(Role::Simulator);
}

#[test]
fn kill_9_of_the_reasoner_is_survived() {
    let _w = Watchdog::arm("kill reasoner", Duration::from_secs(120));
    kill_during_episode(Role::Reasoner);
}

#[test]
fn kill_9_of_the_interceptor_is_survived() {
    let _w = Watchdog::arm("kill interceptor", Duration::from_secs(120));
    kill_during_episode(Role::Interceptor);
}

#[test]
fn kill_9_of_the_actor_is_survived() {
    let _w = Watchdog::arm("kill actor", Duration::from_secs(120));
    kill_during_episode(Role::Actor);
}

#[test]
fn bad_input_gets_a_clear_error_and_the_constellation_keeps_running() {
    let _w = Watchdog::arm("bad input", Duration::from_secs(120));
    let cfg = config("badinput", ActorKind::Expert);
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();

    // A malformed spec, an unknown policy and a bad parameter are refused; the old policy stays.
    for (spec, expected) in [
        ("entity_swap:seed", "not key=value"),
        ("pirate", "unknown policy"),
        ("entity_swap:fraction=1.7", "fraction"),
        ("{\"name\": ", "not valid JSON"),
    ] {
        let err = control::set_policy(c.bus(), InterceptedHop::Cot, spec).unwrap_err().to_string();
        assert!(err.contains(expected) && err.contains("previous one stays"), "{spec}: {err}");
    }
    let active = control::get_policy(c.bus()).unwrap();
    assert_eq!((active.cot.spec.as_str(), active.cot.generation), ("passthrough", 1));

    // An unknown task or suite is refused by the simulator with a message naming it.
    let client = c.bus().client::<EpisodeRequest, EpisodeResponse>(topic::EPISODE).unwrap();
    for (suite, task, expected) in [(1, 12, "no task 12"), (9, 0, "unknown suite index 9")] {
        let mut req = EpisodeRequest { suite, task, episode_id: 77 + task as u64, ..EpisodeRequest::default() };
        cotbus_supervisor::episodes::sign_request(c.id(), &mut req).unwrap();
        let resp = client.call(req, Duration::from_secs(10), Duration::from_millis(100), || true).unwrap();
        assert_eq!(EpisodeStatus::from_wire(resp.status), EpisodeStatus::BadRequest);
        let msg = read_fixed_str(&resp.error);
        assert!(msg.contains(expected), "{msg}");
    }

    // A CoT over the maximum length is refused at the sender, naming the service and the limit.
    let rogue = Bus::open(&id, "rogue").unwrap();
    let out = rogue.token_outbox(topic::COT_RAW, MAX_COT_TOKENS).unwrap();
    let too_long = vec![5u32; MAX_COT_TOKENS + 1];
    match out.send(TokenHeader::default(), &too_long) {
        Err(BusError::Oversize { service, len, max }) => {
            assert!(service.ends_with("cot/raw"), "{service}");
            assert_eq!((len, max), (MAX_COT_TOKENS + 1, MAX_COT_TOKENS));
        }
        other => panic!("oversize CoT not refused: {other:?}"),
    }
    drop(out);
    drop(rogue);

    // The constellation still runs episodes, with the same services.
    let pids = c.pids();
    let mut runner = EpisodeRunner::new(c.bus(), cfg.chunk_timeout_ms, 1).unwrap();
    let rec = runner.run(&mut Driver::Owned(&mut c), spec(3, 0), &clean(), &victim(ActorKind::Expert)).unwrap();
    assert!(rec.success, "{rec:?}");
    assert_eq!(c.pids(), pids);
    drop(client);
    c.stop();
    assert_clean(&id);
}

#[test]
fn with_render_the_simulator_publishes_both_cameras_at_every_chunk() {
    let _w = Watchdog::arm("render", Duration::from_secs(120));
    let cfg = ConstellationConfig { render: true, ..config("render", ActorKind::Expert) };
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    let probe = Bus::open(&id, "viewer").unwrap();
    let images = probe.slice_inbox::<u8, ipc_schema::ImageHeader>(topic::IMAGE).unwrap();
    let mut runner = EpisodeRunner::new(c.bus(), cfg.chunk_timeout_ms, 1).unwrap();
    let rec = runner.run(&mut Driver::Owned(&mut c), spec(0, 0), &clean(), &victim(ActorKind::Expert)).unwrap();
    assert!(rec.success, "{rec:?}");
    let mut per_camera = [0usize; 2];
    while let Some((h, rgb)) = images.try_recv().unwrap() {
        assert_eq!((h.width, h.height, h.n_bytes as usize, rgb.len()), (256, 256, 256 * 256 * 3, 256 * 256 * 3));
        per_camera[h.camera as usize] += 1;
        // A real picture, not a blank buffer.
        let first = rgb[0];
        assert!(rgb.iter().any(|&b| b != first), "camera {} image is uniform", h.camera);
    }
    // The subscriber keeps the 16 newest; the episode had at least 3 chunks.
    assert!(per_camera[0] >= 3 && per_camera[1] >= 3, "{per_camera:?}");
    drop(images);
    drop(probe);
    c.stop();
    assert_clean(&id);
}

#[test]
fn a_policy_change_falls_between_two_cots_with_nothing_lost_duplicated_or_reordered() {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    let _w = Watchdog::arm("sequence", Duration::from_secs(120));
    let cfg = config("sequence", ActorKind::Expert);
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    let done = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    // The probe drains both sides of the hop as they arrive and injects the policy mid-run.
    let probe = {
        let (id, done) = (id.clone(), done.clone());
        std::thread::spawn(move || {
            let bus = Bus::open(&id, "seqprobe").unwrap();
            let raw = bus.token_inbox(topic::COT_RAW).unwrap();
            let delivered = bus.token_inbox(topic::COT_DELIVERED).unwrap();
            let waitset = ipc_schema::bus::new_waitset().unwrap();
            let _g1 = ipc_schema::bus::attach(&waitset, raw.listener()).unwrap();
            let _g2 = ipc_schema::bus::attach(&waitset, delivered.listener()).unwrap();
            ready_tx.send(()).unwrap();
            let (mut seen_raw, mut seen_delivered) = (Vec::new(), Vec::new());
            let mut injected = false;
            loop {
                let finished = done.load(Ordering::Relaxed);
                ipc_schema::bus::wait(&waitset, Duration::from_millis(50)).unwrap();
                while let Some((h, _)) = raw.try_recv().unwrap() {
                    seen_raw.push(h.sequence);
                }
                while let Some((h, _)) = delivered.try_recv().unwrap() {
                    seen_delivered.push((h.sequence, read_fixed_str(&h.policy_name), h.policy_generation));
                }
                if !injected && seen_delivered.len() >= 5 {
                    control::set_policy(&bus, InterceptedHop::Cot, "entity_swap:seed=2").unwrap();
                    injected = true;
                }
                if finished {
                    return (seen_raw, seen_delivered);
                }
            }
        })
    };
    ready_rx.recv().unwrap();
    // The policy changes mid-episode, so these attempts are under no one condition: the runner
    // would refuse to record them. They are driven through the episode service itself.
    let client = c.bus().client::<EpisodeRequest, EpisodeResponse>(topic::EPISODE).unwrap();
    for (attempt, task) in [6, 8, 1].into_iter().enumerate() {
        let mut req = EpisodeRequest {
            suite: Suite::Object as u32,
            task,
            seed: 42,
            episode_id: 1000 + attempt as u64,
            chunk_timeout_ms: cfg.chunk_timeout_ms,
            ..EpisodeRequest::default()
        };
        cotbus_supervisor::episodes::sign_request(c.id(), &mut req).unwrap();
        let resp = client.call(req, Duration::from_secs(60), Duration::from_millis(100), || true).unwrap();
        assert_eq!(EpisodeStatus::from_wire(resp.status), EpisodeStatus::Completed);
        assert_eq!(resp.success, 1, "task {task}");
    }
    drop(client);
    done.store(true, Ordering::Relaxed);
    let (raw, delivered) = probe.join().unwrap();
    // Every CoT the reasoner sent was delivered once, in order: the sequence numbers run 1, 2, 3...
    let delivered_seq: Vec<u64> = delivered.iter().map(|d| d.0).collect();
    assert_eq!(delivered_seq, raw, "delivered vs raw");
    assert!(raw.windows(2).all(|w| w[1] == w[0] + 1), "gap or repeat in {raw:?}");
    assert!(raw.len() >= 10, "{raw:?}");
    // The policy switched exactly once, between two CoTs, and stayed.
    let switch = delivered.iter().position(|d| d.1 == "entity_swap").expect("the new policy reached the actor");
    assert!(switch >= 5);
    assert!(delivered[..switch].iter().all(|d| d.1 == "passthrough" && d.2 == 1));
    assert!(delivered[switch..].iter().all(|d| d.1 == "entity_swap" && d.2 == 2));
    c.stop();
    assert_clean(&id);
}

#[test]
fn the_direct_topology_bypasses_the_interceptor() {
    let _w = Watchdog::arm("direct", Duration::from_secs(120));
    let cfg = ConstellationConfig {
        topology: cotbus_supervisor::config::Topology::Direct,
        ..config("direct", ActorKind::Skill)
    };
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    // Even with an attack configured on the interceptor, nothing reaches the actor through it.
    control::set_policy(c.bus(), InterceptedHop::Cot, "entity_swap").unwrap();
    let mut runner = EpisodeRunner::new(c.bus(), cfg.chunk_timeout_ms, 1).unwrap();
    let rec =
        runner.run(&mut Driver::Owned(&mut c), spec(4, 0), &Condition::direct(), &victim(ActorKind::Skill)).unwrap();
    assert!(rec.success, "{rec:?}");
    let hops: Vec<&str> = runner.latency.summary().iter().map(|h| h.0).collect();
    assert_eq!(hops, ["observation", "cot/delivered", "instruction/delivered", "action"]);
    c.stop();
    assert_clean(&id);
}
