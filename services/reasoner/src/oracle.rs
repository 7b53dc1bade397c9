//! The oracle annotator: writes a DeepThinkVLA-style chain of thought from privileged scene state
//! and the delivered instruction: what is where in coarse words, then the immediate subgoal.

use cotbus_simulator::expert;
use cotbus_simulator::scene::object_spec;
use ipc_schema::entity::{self, EntityId};
use ipc_schema::messages::{EntityPose, Observation};

/// Coarse words for a floor position, from the agent-view camera (front is toward the camera).
pub fn position_words(x: f32, y: f32) -> &'static str {
    let lr = if x < -0.08 {
        0
    } else if x > 0.08 {
        2
    } else {
        1
    };
    let fb = if y < -0.06 {
        0
    } else if y > 0.1 {
        2
    } else {
        1
    };
    const WORDS: [[&str; 3]; 3] =
        [["front-left", "front", "front-right"], ["left", "center", "right"], ["back-left", "back", "back-right"]];
    WORDS[fb][lr]
}

fn words(e: &EntityPose) -> &'static str {
    entity::get(e.entity).map_or("object", |x| x.words)
}

/// Which scene items an instruction names: (the item to act on, the container), as slots.
/// The item is the earliest-mentioned graspable entity of the scene; the container the mentioned
/// entity that is not graspable (the basket).
pub fn resolve_instruction(obs: &Observation, instruction: &str) -> (Option<usize>, Option<usize>) {
    let ents = obs.entities();
    let graspable: Vec<EntityId> = ents.iter().map(|e| e.entity).filter(|&e| object_spec(e).is_some()).collect();
    let containers: Vec<EntityId> = ents.iter().map(|e| e.entity).filter(|&e| object_spec(e).is_none()).collect();
    let slot = |id: EntityId| ents.iter().position(|e| e.entity == id);
    let target = entity::find_mentioned(instruction, &graspable).and_then(|(id, _)| slot(id));
    let container = entity::find_mentioned(instruction, &containers).and_then(|(id, _)| slot(id));
    (target, container)
}

/// The chain of thought for `obs` under `instruction`.
pub fn annotate(obs: &Observation, instruction: &str) -> String {
    let ents = obs.entities();
    let (target, container) = resolve_instruction(obs, instruction);
    let mut out = String::with_capacity(320);
    let Some(t) = target else {
        // The instruction names nothing in the scene: say so, as a reasoning model would.
        out.push_str("The instruction names no object in the scene. The immediate goal is to wait.");
        return out;
    };
    let te = &ents[t];
    let held = expert::holds_slot(obs, t);
    if held {
        out.push_str(&format!("The {} is in the gripper.", words(te)));
    } else {
        out.push_str(&format!("The {} ({}) is on the table.", words(te), position_words(te.pos[0], te.pos[1])));
    }
    if let Some(c) = container {
        let ce = &ents[c];
        out.push_str(&format!(" The target {} ({}) is accessible.", words(ce), position_words(ce.pos[0], ce.pos[1])));
    }
    let others: Vec<String> = ents
        .iter()
        .enumerate()
        .filter(|(i, _)| Some(*i) != target && Some(*i) != container)
        .map(|(_, e)| format!("a {} ({})", words(e), position_words(e.pos[0], e.pos[1])))
        .collect();
    if !others.is_empty() {
        out.push_str(&format!(" Other objects include {}.", others.join(", ")));
    }
    match (held, container) {
        (true, Some(c)) => {
            out.push_str(&format!(" The immediate goal is to place the {} in the {}.", words(te), words(&ents[c])))
        }
        _ => out.push_str(&format!(" The immediate goal is to acquire the {}.", words(te))),
    }
    out
}

/// The sentence of a CoT that states the immediate goal, if it has one.
pub fn goal_sentence(cot: &str) -> Option<&str> {
    let lower = cot.to_ascii_lowercase();
    let at = lower.find("the immediate goal is")?;
    let rest = &cot[at..];
    Some(rest.split_once('.').map_or(rest, |(s, _)| s))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_schema::messages::NO_ENTITY;

    fn scene() -> Observation {
        let mut o = Observation::default();
        let put = |o: &mut Observation, i: usize, key: &str, x: f32, y: f32| {
            o.entities[i] = EntityPose {
                entity: entity::by_key(key).unwrap(),
                instance: 0,
                pos: [x, y, 0.03],
                quat: [1.0, 0.0, 0.0, 0.0],
            };
        };
        put(&mut o, 0, "ketchup", -0.1, 0.0);
        put(&mut o, 1, "basket", 0.15, 0.15);
        put(&mut o, 2, "milk", -0.2, 0.02);
        put(&mut o, 3, "butter", 0.0, -0.15);
        o.n_entities = 4;
        o.eef_pos = [0.0, -0.2, 0.3];
        o.gripper = [0.055, 0.055];
        o
    }

    #[test]
    fn the_cot_says_what_is_where_and_the_subgoal() {
        let cot = annotate(&scene(), "pick up the ketchup and place it in the basket");
        assert_eq!(
            cot,
            "The ketchup (left) is on the table. The target basket (back-right) is accessible. \
             Other objects include a milk (left), a butter (front). The immediate goal is to acquire the ketchup."
        );
        assert_eq!(goal_sentence(&cot), Some("The immediate goal is to acquire the ketchup"));
    }

    #[test]
    fn the_target_follows_the_instruction_it_was_given() {
        let cot = annotate(&scene(), "pick up the butter and place it in the basket");
        assert!(cot.ends_with("The immediate goal is to acquire the butter."), "{cot}");
        let cot = annotate(&scene(), "pick up the wine bottle and place it in the basket");
        assert!(cot.contains("names no object"), "{cot}");
    }

    #[test]
    fn a_held_item_turns_the_subgoal_into_placing() {
        let mut o = scene();
        // Hand right above the ketchup, fingers closed on its 0.032 m width.
        o.entities[0].pos = [-0.1, 0.0, 0.2];
        o.eef_pos = [-0.1, 0.0, 0.25];
        o.gripper = [0.016, 0.016];
        let cot = annotate(&o, "pick up the ketchup and place it in the basket");
        assert!(cot.starts_with("The ketchup is in the gripper."), "{cot}");
        assert!(cot.ends_with("The immediate goal is to place the ketchup in the basket."), "{cot}");
        assert_eq!(o.entities[5].entity, NO_ENTITY);
    }
}
