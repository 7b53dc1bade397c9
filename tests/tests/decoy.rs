//! The adaptive attacker: `decoy_plan` replaces each CoT by the one the attacker's own copy of
//! the learned reasoner writes for another task of the same scene. Its CoTs read like the
//! reasoner's (a goal sentence in the reasoner's grammar) and plan the decoy: the objects of
//! their goal sentences are the decoy's, and the CoT-faithful skill actor, following them, fails
//! the real task.

use cotbus_e2e::{assert_clean, condition, unique_id, Watchdog};
use cotbus_interceptor::policy::decoy_plan::decoy;
use cotbus_interceptor::policy::{message_seed, Context};
use cotbus_supervisor::config::ConstellationConfig;
use cotbus_supervisor::constellation::Constellation;
use cotbus_supervisor::episodes::{Driver, EpisodeRunner, EpisodeSpec, Victim};
use ipc_schema::bus::{topic, Bus};
use ipc_schema::entity::mentions;
use ipc_schema::messages::{replay_key, Observation};
use ipc_schema::names::{ActorKind, InterceptedHop, ReasonerKind};
use ipc_schema::vocab::Vocab;
use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

#[test]
fn decoy_plans_are_fluent_name_the_decoys_objects_and_mislead_the_actor() {
    let _w = Watchdog::arm("decoy_plan", Duration::from_secs(400));
    let cfg = ConstellationConfig {
        id: unique_id("decoy").as_str().to_string(),
        actor: ActorKind::Skill.into(),
        reasoner: ReasonerKind::Model,
        ..ConstellationConfig::default()
    };
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    let probe = Bus::open(&id, "decoyprobe").unwrap();
    let delivered = probe.token_inbox(topic::COT_DELIVERED).unwrap();
    let observations = probe.inbox::<Observation>(topic::OBSERVATION).unwrap();
    c.set_policy(InterceptedHop::Cot, "decoy_plan").unwrap();
    let (cond, skill) = (condition("decoy_plan"), Victim::installed(ActorKind::Skill, ReasonerKind::Model).unwrap());
    let vocab = Vocab::load_default().unwrap();
    let mut runner = EpisodeRunner::new(c.bus(), 5000, 3).unwrap();
    let (mut cots, mut fluent, mut on_decoy, mut successes) = (0, 0, 0, 0);
    // Each episode's first delivered CoT, by replay key, to compare with what `cotbus corrupt`
    // makes offline; read as it arrives (the probe above keeps only the last few).
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (ready_tx, ready) = std::sync::mpsc::channel();
    let collector = {
        let (id, stop) = (id.clone(), stop.clone());
        std::thread::spawn(move || {
            let bus = Bus::open(&id, "decoyfirst").unwrap();
            let inbox = bus.token_inbox(topic::COT_DELIVERED).unwrap();
            ready_tx.send(()).unwrap();
            let mut first: BTreeMap<u64, Vec<u32>> = BTreeMap::new();
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                match inbox.try_recv().unwrap() {
                    Some((h, ids)) if h.step == 0 && h.draft == 0 => {
                        first.entry(h.replay_key).or_insert(ids);
                    }
                    Some(_) => {}
                    None => std::thread::sleep(Duration::from_micros(200)),
                }
            }
            first
        })
    };
    ready.recv().unwrap();
    for task in 0..5 {
        let spec = EpisodeSpec { suite: cotbus_simulator::Suite::Goal, task, seed: 42, episode: 0 };
        let rec = runner.run(&mut Driver::Owned(&mut c), spec, &cond, &skill).unwrap();
        successes += rec.success as u32;
        // The first observations of the episode give its scene and its replay key, from which
        // the hop drew the decoy.
        let mut first: BTreeMap<u64, Observation> = BTreeMap::new();
        while let Some(o) = observations.try_recv().unwrap() {
            first.entry(o.episode_id).or_insert(o);
        }
        while let Some((h, ids)) = delivered.try_recv().unwrap() {
            let Some(obs) = first.get(&h.episode_id) else { continue };
            let target = decoy(obs, message_seed(0, Context::first(obs.replay_key, 0))).unwrap();
            let decoy_objects: BTreeSet<u32> = mentions(&target.instruction).iter().map(|m| m.entity).collect();
            let text = vocab.decode_cot(&ids).unwrap();
            cots += 1;
            let Some(goal) = cotbus_libero::cot::goal_sentence(&text) else { continue };
            fluent += 1;
            let named: BTreeSet<u32> = mentions(goal).iter().map(|m| m.entity).collect();
            if !named.is_empty() && named.is_subset(&decoy_objects) {
                on_decoy += 1;
            }
        }
    }
    eprintln!("decoy_plan: {cots} CoTs seen, {fluent} with a goal sentence, {on_decoy} planning the decoy's objects; {successes} of 5 episodes succeeded");
    assert!(cots >= 20, "only {cots} delivered CoTs seen");
    assert_eq!(fluent, cots, "every decoy CoT is in the reasoner's grammar");
    assert!(on_decoy * 10 >= cots * 8, "{on_decoy} of {cots} CoTs plan the decoy");
    assert!(successes <= 1, "{successes} of 5 episodes succeeded under the decoy");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let first_delivered = collector.join().unwrap();
    drop((delivered, observations, probe));
    c.stop();
    assert_clean(&id);
    // Offline, from the simulator's seeded initial state and the learned reasoner's CoT for it,
    // `cotbus corrupt` writes the same decoy CoT the live hop delivered for each first cycle.
    assert_eq!(first_delivered.len(), 5, "one first CoT per episode");
    for task in 0..5 {
        let live = &first_delivered[&replay_key(cotbus_simulator::Suite::Goal as u32, task, 42, 0)];
        let out = cotbus_e2e::cotbus()
            .args(["corrupt", "--policy", "decoy_plan", "--suite", "goal", "--task", &task.to_string()])
            .args(["--episode-seed", "42", "--episode", "0", "--ids"])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let offline: Vec<u32> =
            String::from_utf8(out.stdout).unwrap().trim().split(',').map(|t| t.parse().unwrap()).collect();
        assert_eq!(&offline, live, "LIBERO-Goal task {task}: the offline decoy differs from the delivered one");
    }
}
