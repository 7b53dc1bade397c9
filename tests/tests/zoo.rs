//! The victim zoo: every shipped member is documented and says how it was trained, `--actor`
//! names it, and a constellation runs its weights (not the shipped actor's) and records it as
//! itself.

use cotbus_e2e::{assert_clean, unique_id, Watchdog};
use cotbus_simulator::Suite;
use cotbus_supervisor::config::ConstellationConfig;
use cotbus_supervisor::constellation::Constellation;
use cotbus_supervisor::episodes::{Driver, EpisodeRunner, EpisodeSpec, Victim};
use ipc_schema::names::{zoo_dir, zoo_members_in, Actor, ActorKind, ReasonerKind};
use std::time::Duration;

fn members() -> Vec<String> {
    let members = zoo_members_in(&zoo_dir());
    assert!(members.len() >= 3, "the zoo ships at least three members, found {members:?}");
    members
}

#[test]
fn every_member_is_documented_and_its_manifest_says_how_it_was_trained() {
    let docs = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/models.md")).unwrap();
    let mut dropouts = std::collections::BTreeSet::new();
    for m in members() {
        assert!(docs.contains(&format!("`{m}`")), "docs/models.md does not describe zoo member {m}");
        let manifest: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(zoo_dir().join(&m).join("actor_reasoning.json")).unwrap())
                .unwrap();
        let train = &manifest["train"];
        // A manifest without a dropout trained every sample with its CoT.
        let dropout = train["cot_dropout"].as_f64().unwrap_or(0.0);
        assert!(train["init"].as_str().is_some_and(|i| !i.is_empty()), "{m}: a member is a fine-tune");
        // The name says the mask, the dropout and the seed the manifest records.
        let mask = match train["cot_mask"].as_str() {
            None | Some("empty") => "dropout",
            Some("noise") => "noise",
            Some(other) => panic!("{m}: unknown cot_mask {other}"),
        };
        assert_eq!(m, format!("{mask}{}-seed{}", (dropout * 100.0).round(), train["seed"]), "{m}: name and manifest");
        dropouts.insert((dropout * 100.0).round() as u32);
    }
    assert!(dropouts.len() >= 3, "the zoo spans at least three CoT dropouts, has {dropouts:?}");
}

#[test]
fn a_member_is_an_actor_of_its_own_in_the_constellation_and_in_the_records() {
    let _w = Watchdog::arm("zoo", Duration::from_secs(300));
    let name = members().into_iter().next_back().unwrap();
    let member: Actor = name.parse().unwrap();
    assert_eq!(member, Actor::Zoo(name.clone()));
    // Its weights are not the shipped actor's: on the same input the two decoders differ.
    let task = cotbus_simulator::suite::task(Suite::Goal, 3).unwrap();
    let mut env = cotbus_simulator::Env::new(task).unwrap();
    env.reset(0);
    let obs = env.observation(1, 300);
    let vocab = ipc_schema::vocab::Vocab::load_default().unwrap();
    let (instruction_ids, cot) = (
        vocab.encode(&task.instruction).unwrap(),
        "The immediate goal is to open the top drawer of the wooden cabinet.",
    );
    let cot_ids = vocab.encode_cot(cot).unwrap();
    let input = cotbus_actor::DecoderInput {
        observation: &obs,
        instruction: &task.instruction,
        cot,
        instruction_ids: &instruction_ids,
        cot_ids: &cot_ids,
    };
    let shipped = cotbus_actor::decoder(ActorKind::Reasoning).unwrap().decode(&input);
    let own = cotbus_actor::decoder(member.clone()).unwrap().decode(&input);
    assert_ne!(shipped, own, "{name} decodes as the shipped actor does");

    let cfg = ConstellationConfig {
        id: unique_id("zoo").as_str().to_string(),
        actor: member.clone(),
        reasoner: ReasonerKind::Model,
        ..ConstellationConfig::default()
    };
    let mut c = Constellation::start(&cfg).unwrap();
    let id = c.id().clone();
    let victim = Victim::installed(member, ReasonerKind::Model).unwrap();
    let shipped_victim = Victim::installed(ActorKind::Reasoning, ReasonerKind::Model).unwrap();
    assert_ne!(victim.assets.digest, shipped_victim.assets.digest);
    let mut runner = EpisodeRunner::new(c.bus(), cfg.chunk_timeout_ms, 1).unwrap();
    let spec = EpisodeSpec { suite: Suite::Object, task: 0, seed: 42, episode: 0 };
    let rec = runner.run(&mut Driver::Owned(&mut c), spec, &cotbus_e2e::clean(), &victim).unwrap();
    assert_eq!((rec.model.as_str(), rec.actor.as_str()), (name.as_str(), name.as_str()));
    let weights: Vec<&String> = rec.weights.keys().collect();
    assert!(
        weights.contains(&&format!("zoo/{name}/actor_reasoning.safetensors")),
        "the record names the member's weights file: {weights:?}"
    );
    c.stop();
    assert_clean(&id);
}
