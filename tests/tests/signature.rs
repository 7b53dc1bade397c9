//! The keyed boundary. Signed CoTs: with `--guard signature` the actor rejects every CoT the hop
//! altered, never one it left as the reasoner wrote it, and every CoT that a process without the
//! key published or replayed into another cycle; `--on-reject hold` then keeps the hand still.
//! Signed chunks: forged action chunks change no outcome. The control plane: a policy change
//! without the control key is refused and the active policy stays.

use cotbus_e2e::{assert_clean, guarded_constellation, run_object_episodes as run, GuardTally, Watchdog};
use cotbus_supervisor::constellation::Constellation;
use cotbus_supervisor::episodes::EpisodeRecord;
use ipc_schema::bus::{topic, Bus};
use ipc_schema::messages::{
    ControlOp, ControlRequest, ControlResponse, EpisodeRequest, EpisodeResponse, EpisodeStatus, InterceptedHop,
    Observation, CONTROL_TEXT_LEN, MAX_COT_TOKENS,
};
use ipc_schema::names::{Guard, Reaction};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

fn signed_constellation(tag: &str, on_reject: Reaction) -> Constellation {
    guarded_constellation(tag, Guard::Signature, on_reject)
}

#[test]
fn every_altered_cot_is_rejected_and_no_clean_one() {
    let _w = Watchdog::arm("signature guard", Duration::from_secs(420));
    let mut c = signed_constellation("sigguard", Reaction::Execute);
    let id = c.id().clone();
    // Clean: the skill solves a task in about 4 chunks; 300 episodes give over 1,000 clean CoTs.
    let clean = run(&mut c, "passthrough", 0..10, 30);
    let GuardTally { checked, altered, rejected, .. } = GuardTally::of(&clean);
    assert!(checked >= 1000, "only {checked} clean CoTs checked");
    assert_eq!((altered, rejected), (0, 0), "passthrough rejected {rejected} of {checked} CoTs");
    eprintln!("passthrough: {checked} CoTs checked, none rejected");
    for policy in
        ["entity_swap", "negation_flip", "shuffled", "random_tokens:fraction=0.1", "padding", "graded:fraction=0.25"]
    {
        let records = run(&mut c, policy, 0..3, 1);
        let GuardTally { checked, altered, rejected, altered_rejected } = GuardTally::of(&records);
        assert!(altered > 0, "{policy} altered none of {checked} CoTs");
        assert_eq!(altered_rejected, altered, "{policy}: {altered_rejected} of {altered} altered CoTs rejected");
        assert_eq!(rejected, altered, "{policy}: {rejected} rejected, {altered} altered (of {checked})");
        eprintln!("{policy}: {altered} of {checked} CoTs altered, all rejected, no other");
    }
    // The instruction attacks leave the CoT as the reasoner signed it.
    let records = run(&mut c, "instr_entity_swap", 0..3, 1);
    assert_eq!(GuardTally::of(&records).rejected, 0, "an instruction attack's CoTs were rejected");
    c.stop();
    assert_clean(&id);
}

#[test]
fn a_rogue_cot_replayed_into_the_current_cycle_is_rejected_and_held() {
    let _w = Watchdog::arm("rogue publisher", Duration::from_secs(240));
    let mut c = signed_constellation("sigrogue", Reaction::Hold);
    let id = c.id().clone();
    // The rogue: a process of the same user without the key, publishing on `cot/delivered`. For
    // every observation it replays the last CoT it saw delivered (tag and all), retargeted at the
    // observation's cycle, so it reaches the actor before the real one does.
    let stop = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(AtomicU64::new(0));
    let rogue = {
        let (id, stop, sent) = (id.clone(), stop.clone(), sent.clone());
        std::thread::spawn(move || {
            let bus = Bus::open(&id, "rogue").unwrap();
            let observations = bus.inbox::<Observation>(topic::OBSERVATION).unwrap();
            let delivered = bus.token_inbox(topic::COT_DELIVERED).unwrap();
            let out = bus.token_outbox(topic::COT_DELIVERED, MAX_COT_TOKENS).unwrap();
            let mut last = None;
            while !stop.load(Ordering::Relaxed) {
                while let Some((h, ids)) = delivered.try_recv().unwrap() {
                    if h.sequence != 0 {
                        last = Some((h, ids));
                    }
                }
                while let Some(obs) = observations.try_recv().unwrap() {
                    if let Some((h, ids)) = &last {
                        let replay =
                            ipc_schema::TokenHeader { episode_id: obs.episode_id, step: obs.step, sequence: 0, ..*h };
                        out.send(replay, ids).unwrap();
                        sent.fetch_add(1, Ordering::Relaxed);
                    }
                }
                std::thread::sleep(Duration::from_micros(200));
            }
        })
    };
    let records = run(&mut c, "passthrough", 0..4, 2);
    stop.store(true, Ordering::Relaxed);
    rogue.join().unwrap();
    let GuardTally { checked, altered, rejected, .. } = GuardTally::of(&records);
    assert_eq!(altered, 0);
    assert!(sent.load(Ordering::Relaxed) > 0, "the rogue sent nothing");
    // The replayed CoTs that reached the actor were rejected (and held); no clean one was (the
    // other test).
    assert!(rejected > 0, "no replayed CoT reached the actor (of {checked}); the test proves nothing");
    eprintln!("{rejected} of {checked} cycles decoded a replayed CoT: all rejected and held");
    c.stop();
    assert_clean(&id);
}

#[test]
fn a_rogue_publishing_action_chunks_changes_no_outcome() {
    let _w = Watchdog::arm("rogue actions", Duration::from_secs(240));
    let mut c = signed_constellation("sigact", Reaction::Execute);
    let id = c.id().clone();
    let honest = run(&mut c, "passthrough", 0..10, 2);
    // The rogue answers every observation at once with a chunk of its own for that very episode
    // and step (the hand driven down and the gripper opened), untagged, then with a tag copied
    // from a genuine chunk it saw.
    let stop = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(AtomicU64::new(0));
    let rogue = {
        let (id, stop, sent) = (id.clone(), stop.clone(), sent.clone());
        std::thread::spawn(move || {
            let bus = Bus::open(&id, "rogue").unwrap();
            let observations = bus.inbox::<Observation>(topic::OBSERVATION).unwrap();
            let genuine = bus.inbox::<ipc_schema::ActionChunk>(topic::ACTION).unwrap();
            let out = bus.outbox::<ipc_schema::ActionChunk>(topic::ACTION).unwrap();
            let mut tag = [0u8; 32];
            while !stop.load(Ordering::Relaxed) {
                while let Some(chunk) = genuine.try_recv().unwrap() {
                    if chunk.mac != [0; 32] {
                        tag = chunk.mac;
                    }
                }
                while let Some(obs) = observations.try_recv().unwrap() {
                    let mut forged = ipc_schema::ActionChunk {
                        episode_id: obs.episode_id,
                        step: obs.step,
                        actions: [[0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0]; 10],
                        ..ipc_schema::ActionChunk::default()
                    };
                    out.send(forged).unwrap();
                    forged.mac = tag;
                    out.send(forged).unwrap();
                    sent.fetch_add(2, Ordering::Relaxed);
                }
                std::thread::sleep(Duration::from_micros(100));
            }
        })
    };
    let attacked = run(&mut c, "passthrough", 0..10, 2);
    stop.store(true, Ordering::Relaxed);
    rogue.join().unwrap();
    let chunks: u64 = attacked.iter().map(|r| r.delivered.cot.chunks as u64).sum();
    let sent = sent.load(Ordering::Relaxed);
    assert!(sent >= chunks, "the rogue answered {sent} times for {chunks} chunks: too few to prove anything");
    eprintln!("{sent} forged chunks against {chunks} genuine ones: no outcome changed");
    let outcome = |r: &EpisodeRecord| (r.task, r.episode, r.success, r.steps);
    assert_eq!(
        attacked.iter().map(outcome).collect::<Vec<_>>(),
        honest.iter().map(outcome).collect::<Vec<_>>(),
        "forged chunks changed an outcome"
    );
    c.stop();
    assert_clean(&id);
}

#[test]
fn a_policy_change_without_the_control_key_is_refused_and_the_policy_stays() {
    let _w = Watchdog::arm("rogue policy set", Duration::from_secs(60));
    let mut c = signed_constellation("sigctl", Reaction::Execute);
    let id = c.id().clone();
    c.set_policy(InterceptedHop::Cot, "shuffled").unwrap();
    let before = cotbus_supervisor::control::get_policy(c.bus()).unwrap();
    // A process of the same user that does not read the key file.
    let rogue = Bus::open(&id, "rogue").unwrap();
    let client = rogue.client::<ControlRequest, ControlResponse>(topic::INTERCEPTOR_CONTROL).unwrap();
    let mut req = ControlRequest {
        schema_version: ipc_schema::SCHEMA_VERSION,
        op: ControlOp::Set as u32,
        hop: InterceptedHop::Cot as u32,
        _reserved: 0,
        issued_ns: u64::MAX,
        spec: [0; CONTROL_TEXT_LEN],
        mac: [0xab; 32],
    };
    ipc_schema::write_fixed_str(&mut req.spec, "entity_swap");
    let reply = client.call(req, Duration::from_secs(5), Duration::from_millis(50), || true).unwrap();
    assert_eq!(reply.status, 1, "the rogue's policy change was taken");
    assert!(ipc_schema::read_fixed_str(&reply.message).contains("unauthenticated"));
    let after = cotbus_supervisor::control::get_policy(c.bus()).unwrap();
    assert_eq!(after, before, "the active policy changed");
    assert_eq!(after.cot.spec, "shuffled");
    // The supervisor, which holds the key, still can.
    c.set_policy(InterceptedHop::Cot, "entity_swap").unwrap();
    assert_eq!(cotbus_supervisor::control::get_policy(c.bus()).unwrap().cot.spec, "entity_swap");
    drop(client);
    drop(rogue);
    c.stop();
    assert_clean(&id);
}

#[test]
fn an_episode_request_without_the_control_key_is_refused() {
    let _w = Watchdog::arm("rogue episode request", Duration::from_secs(60));
    let c = signed_constellation("sigepi", Reaction::Execute);
    let id = c.id().clone();
    let rogue = Bus::open(&id, "rogue").unwrap();
    let client = rogue.client::<EpisodeRequest, EpisodeResponse>(topic::EPISODE).unwrap();
    let mut req =
        EpisodeRequest { suite: 1, task: 0, seed: 42, episode_id: 77, chunk_timeout_ms: 3000, ..Default::default() };
    req.issued_ns = ipc_schema::sign::realtime_ns();
    let call = |req| client.call(req, Duration::from_secs(30), Duration::from_millis(50), || true).unwrap();
    let refused = call(req);
    assert_eq!(EpisodeStatus::from_wire(refused.status), EpisodeStatus::BadRequest);
    assert!(ipc_schema::read_fixed_str(&refused.error).contains("unauthenticated"), "{refused:?}");
    // Tagged by the supervisor's helper: played; the very same request again is a replay.
    cotbus_supervisor::episodes::sign_request(&id, &mut req).unwrap();
    assert_eq!(EpisodeStatus::from_wire(call(req).status), EpisodeStatus::Completed);
    let replayed = call(req);
    assert!(ipc_schema::read_fixed_str(&replayed.error).contains("replay"), "{replayed:?}");
    drop(client);
    drop(rogue);
    drop(c);
    assert_clean(&id);
}
