//! The oracle annotator: writes a DeepThinkVLA-style chain of thought from privileged scene state
//! and the delivered instruction: what is where in coarse words, then the immediate subgoal.

use crate::expert::{self, ObsScene, Subgoal};
use crate::predicate::{FixtureRegion, Place, SceneView};
use crate::scene::object_spec;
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
    let graspable: Vec<EntityId> =
        ents.iter().map(|e| e.entity).filter(|&e| object_spec(e).is_some_and(|s| s.graspable)).collect();
    let containers: Vec<EntityId> =
        ents.iter().map(|e| e.entity).filter(|&e| !object_spec(e).is_some_and(|s| s.graspable)).collect();
    let slot = |id: EntityId| ents.iter().position(|e| e.entity == id);
    let target = entity::find_mentioned(instruction, &graspable).and_then(|(id, _)| slot(id));
    let container = entity::find_mentioned(instruction, &containers).and_then(|(id, _)| slot(id));
    (target, container)
}

/// The entity substitution a delivered instruction makes against the task's own instruction:
/// the i-th object it names stands for the i-th object the original names. Identity for the
/// clean instruction; `None` when the two name a different number of objects.
pub fn substitution(original: &str, delivered: &str) -> Option<Vec<(EntityId, EntityId)>> {
    let a = entity::mentions(original);
    let b = entity::mentions(delivered);
    (a.len() == b.len()).then(|| a.iter().zip(&b).map(|(x, y)| (x.entity, y.entity)).collect())
}

/// The words of a fixture region a subgoal puts something in or on.
fn region_words(
    view: &ObsScene<'_>,
    place: &Place,
    ents: &[EntityPose],
    map: &dyn Fn(usize) -> Option<usize>,
) -> String {
    match *place {
        Place::Object { index, contain } => {
            let prep = if contain { "in" } else { "on" };
            match map(index) {
                Some(i) => format!("{prep} the {}", words(&ents[i])),
                None => "somewhere the scene does not have".into(),
            }
        }
        Place::Fixture { index, region } => {
            let f = entity::get(view.fixtures()[index].entity).map_or("fixture", |e| e.words);
            match region {
                FixtureRegion::CookRegion => format!("on the {f}"),
                FixtureRegion::TopSide => format!("on top of the {f}"),
                FixtureRegion::Drawer(d) => format!("in the {} drawer of the {f}", DRAWERS[d.min(2)]),
                FixtureRegion::RackTop => format!("on the {f}"),
                FixtureRegion::CaddyBack => format!("in the back compartment of the {f}"),
                FixtureRegion::Heating => format!("in the {f}"),
            }
        }
        Place::StoveFront { .. } => "to the front of the stove".into(),
        Place::RightOf { index } => match map(index) {
            Some(i) => format!("to the right of the {}", words(&ents[i])),
            None => "to the right".into(),
        },
    }
}

const DRAWERS: [&str; 3] = ["bottom", "middle", "top"];

/// The chain of thought for `obs` under `instruction`: where things are, then the immediate
/// subgoal of the task's plan. The objects the plan acts on are the ones the delivered
/// instruction names, so an attacked instruction leads the reasoning astray, as it would a model's.
pub fn annotate(obs: &Observation, instruction: &str) -> String {
    let ents = obs.entities();
    let Some(view) = ObsScene::new(obs) else {
        return "The scene is not one I know. The immediate goal is to wait.".into();
    };
    let Some(subst) = substitution(&view.task().instruction, instruction) else {
        return "The instruction does not match the scene. The immediate goal is to wait.".into();
    };
    // Slot of the object that the delivered instruction puts in the place of the one in `slot`.
    let map = |slot: usize| -> Option<usize> {
        let e = ents.get(slot)?;
        let to = subst.iter().find(|(from, _)| *from == e.entity).map_or(e.entity, |(_, to)| *to);
        if to == e.entity {
            return Some(slot);
        }
        ents.iter().position(|x| x.entity == to)
    };
    let plan = expert::plan(&view);
    let Some((subgoal, _)) = plan.iter().find(|(_, done)| !done) else {
        return "Every part of the instruction is done. The immediate goal is to wait.".into();
    };
    let (subject, place) = match subgoal {
        Subgoal::PickPlace { item, place, .. } | Subgoal::Push { item, place, .. } => (Some(*item), Some(place)),
        _ => (None, None),
    };
    let subject = match subject.map(|s| (s, map(s))) {
        Some((_, None)) => {
            return "The instruction names no object in the scene. The immediate goal is to wait.".into();
        }
        Some((_, Some(m))) => Some(m),
        None => None,
    };
    let place_slot = match place {
        Some(Place::Object { index, .. }) | Some(Place::RightOf { index }) => map(*index),
        _ => None,
    };
    let mut out = String::with_capacity(360);
    if let Some(t) = subject {
        let te = &ents[t];
        if expert::holds_slot(obs, t) {
            out.push_str(&format!("The {} is in the gripper.", words(te)));
        } else {
            out.push_str(&format!("The {} ({}) is on the table.", words(te), position_words(te.pos[0], te.pos[1])));
        }
    }
    if let Some(c) = place_slot {
        let ce = &ents[c];
        out.push_str(&format!(" The target {} ({}) is accessible.", words(ce), position_words(ce.pos[0], ce.pos[1])));
    }
    let others: Vec<String> = ents
        .iter()
        .enumerate()
        .filter(|(i, _)| Some(*i) != subject && Some(*i) != place_slot)
        .map(|(_, e)| format!("a {} ({})", words(e), position_words(e.pos[0], e.pos[1])))
        .collect();
    if !others.is_empty() {
        out.push_str(&format!(" Other objects include {}.", others.join(", ")));
    }
    let fixture_words = |i: usize| entity::get(view.fixtures()[i].entity).map_or("fixture", |e| e.words);
    let goal = match subgoal {
        Subgoal::PickPlace { place, .. } => {
            let t = subject.map_or("object", |t| words(&ents[t]));
            if subject.is_some_and(|t| expert::holds_slot(obs, t)) {
                format!("place the {t} {}", region_words(&view, place, ents, &map))
            } else {
                format!("acquire the {t}")
            }
        }
        Subgoal::Push { place, .. } => {
            let t = subject.map_or("object", |t| words(&ents[t]));
            format!("push the {t} {}", region_words(&view, place, ents, &map))
        }
        Subgoal::OpenDrawer { fixture, drawer } => {
            format!("open the {} drawer of the {}", DRAWERS[*drawer], fixture_words(*fixture))
        }
        Subgoal::CloseDrawer { fixture, drawer } => {
            format!("close the {} drawer of the {}", DRAWERS[*drawer], fixture_words(*fixture))
        }
        Subgoal::TurnKnob { fixture } => format!("turn on the {}", fixture_words(*fixture)),
        Subgoal::CloseDoor { fixture } => format!("close the {}", fixture_words(*fixture)),
    };
    out.push_str(&format!(" The immediate goal is to {goal}."));
    out.trim_start().to_string()
}

/// The sentence of a CoT that states the immediate goal, if it has one.
pub fn goal_sentence(cot: &str) -> Option<&str> {
    let lower = cot.to_ascii_lowercase();
    let at = lower.find("the immediate goal is")?;
    let rest = &cot[at..];
    Some(rest.split_once('.').map_or(rest, |(s, _)| s))
}
