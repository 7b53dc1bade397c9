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
use ipc_schema::messages::Observation;
use ipc_schema::names::{ActorKind, InterceptedHop, ReasonerKind};
use ipc_schema::vocab::Vocab;
use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

#[test]
fn decoy_plans_are_fluent_name_the_decoys_objects_and_mislead_the_actor() {
    let _w = Watchdog::arm("decoy_plan", Duration::from_secs(400));
    let cfg = ConstellationConfig {
        id: unique_id("decoy").as_str().to_string(),
        actor: ActorKind::Skill,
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
    drop((delivered, observations, probe));
    c.stop();
    assert_clean(&id);
}
