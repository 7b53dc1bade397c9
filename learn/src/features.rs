//! The observation as the learned models read it: proprioception and one feature row per object
//! and fixture slot, then per part slot (the drawer handles of the scene's cabinet), plus the
//! slots' entity ids. Networks trained before the part slots existed read the leading
//! [`BASE_SLOTS`] only, so the vector grew at its end.

use cotbus_libero::expert::ObsScene;
use cotbus_libero::predicate::{drawer_joint, SceneView};
use cotbus_libero::rotation::{quat_from_axis_angle, yaw_of};
use cotbus_libero::scene::{drawer_handle, FixtureKind, CABINET_DRAWERS};
use ipc_schema::entity::ENTITIES;
use ipc_schema::messages::{Observation, MAX_ENTITIES, MAX_FIXTURE_JOINTS};

/// Fixture slots after the object slots (no scene has more than three fixtures).
pub const MAX_FIXTURES: usize = 4;
/// Object and fixture slots: the observation's objects, then the scene's fixtures.
pub const BASE_SLOTS: usize = MAX_ENTITIES + MAX_FIXTURES;
/// Part slots after them: the handles of the scene's cabinet drawers (bottom, middle, top), where
/// they are now. A fixture slot gives the cabinet's floor position only; to find a handle from it
/// a network must add the drawer's slide (a proprioception input) and the drawer's height, to
/// the 6 mm the grasp needs, and the shipped 2-layer actor did not learn to (5 % success at
/// opening a drawer). The handle slots make a drawer what an object already is: a position
/// relative to the hand.
pub const MAX_PARTS: usize = CABINET_DRAWERS;
/// Slots of the state vector.
pub const SLOTS: usize = BASE_SLOTS + MAX_PARTS;
/// Proprioception: end effector (3 + 3), hand yaw as sin 2y, cos 2y (the gripper is symmetric
/// under a half turn), fingers (2), fixture joints (8).
pub const PROPRIO_DIM: usize = 3 + 3 + 2 + 2 + MAX_FIXTURE_JOINTS;
/// Per slot: position relative to the hand in units of 0.1 m (3), absolute position (3), and the
/// slot's yaw relative to the hand's as sin 2d, cos 2d (2).
pub const SLOT_DIM: usize = 8;
/// Length of the state vector.
pub const STATE_DIM: usize = PROPRIO_DIM + SLOTS * SLOT_DIM;
/// Scale of hand-relative positions: the expert's moves are nearly linear in them.
const REL_SCALE: f32 = 0.1;

/// The observation as the learned models see it: proprioception, then one feature row per slot
/// (see [`PROPRIO_DIM`], [`SLOT_DIM`]). Hand-relative positions make the expert's moves nearly
/// linear in the input, which a small network learns from little data.
pub fn state_vector(obs: &Observation) -> Vec<f32> {
    let hand_yaw = yaw_of(quat_from_axis_angle(obs.eef_axis_angle.map(|v| v as f64))) as f32;
    let mut v = Vec::with_capacity(STATE_DIM);
    v.extend_from_slice(&obs.eef_pos);
    v.extend_from_slice(&obs.eef_axis_angle);
    v.extend_from_slice(&[(2.0 * hand_yaw).sin(), (2.0 * hand_yaw).cos()]);
    v.extend_from_slice(&obs.gripper);
    v.extend_from_slice(&obs.fixture_qpos);
    let mut slot = |pos: [f32; 3], yaw: f32| {
        v.extend(pos.iter().zip(&obs.eef_pos).map(|(p, e)| (p - e) / REL_SCALE));
        v.extend_from_slice(&pos);
        let d = 2.0 * (yaw - hand_yaw);
        v.extend_from_slice(&[d.sin(), d.cos()]);
    };
    for k in 0..MAX_ENTITIES {
        match obs.entities().get(k) {
            Some(e) => slot(e.pos, yaw_of(e.quat.map(|q| q as f64)) as f32),
            None => slot(obs.eef_pos, hand_yaw),
        }
    }
    let view = ObsScene::new(obs);
    let fixtures = view.as_ref().map_or(&[][..], |v| v.fixtures());
    for k in 0..MAX_FIXTURES {
        match fixtures.get(k) {
            Some(f) => slot([f.pos[0] as f32, f.pos[1] as f32, 0.0], 0.0),
            None => slot(obs.eef_pos, hand_yaw),
        }
    }
    let parts = view.as_ref().map_or_else(Vec::new, parts_of);
    for k in 0..MAX_PARTS {
        match parts.get(k) {
            Some(&(_, pos)) => slot(pos, 0.0),
            None => slot(obs.eef_pos, hand_yaw),
        }
    }
    v
}

/// The part slots' (entity, position): the drawer handles of the first cabinet, each where its
/// drawer's slide puts it; the entity is the cabinet's (the handle's height tells the drawers
/// apart).
fn parts_of(view: &ObsScene<'_>) -> Vec<(u32, [f32; 3])> {
    let Some(cabinet) = view.fixtures().iter().find(|f| f.kind == FixtureKind::Cabinet) else { return vec![] };
    (0..CABINET_DRAWERS)
        .map(|d| {
            let slide = view.joint(&drawer_joint(cabinet, d)).unwrap_or(0.0);
            (cabinet.entity, drawer_handle(cabinet, d, slide).map(|p| p as f32))
        })
        .collect()
}

/// Entity ids of the [`SLOTS`]: the observation's objects, the fixtures, then the parts,
/// `u32::MAX` for none.
pub fn entity_ids(obs: &Observation) -> Vec<u32> {
    let mut ids: Vec<u32> = (0..MAX_ENTITIES).map(|k| obs.entities().get(k).map_or(u32::MAX, |e| e.entity)).collect();
    let view = ObsScene::new(obs);
    let fixtures = view.as_ref().map_or(&[][..], |v| v.fixtures());
    ids.extend((0..MAX_FIXTURES).map(|k| fixtures.get(k).map_or(u32::MAX, |f| f.entity)));
    let parts = view.as_ref().map_or_else(Vec::new, parts_of);
    ids.extend((0..MAX_PARTS).map(|k| parts.get(k).map_or(u32::MAX, |p| p.0)));
    ids
}

/// Slots a network reads: the object and fixture slots, and the part slots with `parts`.
pub fn slots_read(parts: bool) -> usize {
    if parts {
        SLOTS
    } else {
        BASE_SLOTS
    }
}

/// The embedding row of an entity id (one shared row for empty slots and unknown ids).
pub fn entity_index(id: u32) -> u32 {
    if (id as usize) < ENTITIES.len() {
        id
    } else {
        ENTITIES.len() as u32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cotbus_simulator::{suite, Env, Suite};

    fn observation(suite_: Suite, task: u32) -> Observation {
        let mut env = Env::new(suite::task(suite_, task).unwrap()).unwrap();
        env.reset(0);
        env.observation(1, 100)
    }

    /// The absolute position in part slot `k`.
    fn part_pos(state: &[f32], k: usize) -> [f32; 3] {
        let at = PROPRIO_DIM + (BASE_SLOTS + k) * SLOT_DIM + 3;
        [state[at], state[at + 1], state[at + 2]]
    }

    #[test]
    fn part_slots_are_the_cabinet_handles_and_follow_their_drawers() {
        // LIBERO-Goal task 0: open the middle drawer of the cabinet.
        let mut obs = observation(Suite::Goal, 0);
        let view = ObsScene::new(&obs).unwrap();
        let cabinet = view.fixtures().iter().find(|f| f.kind == FixtureKind::Cabinet).unwrap().clone();
        let middle =
            view.fixtures().iter().flat_map(|f| f.joints()).position(|j| j == drawer_joint(&cabinet, 1)).unwrap();
        let closed = state_vector(&obs);
        assert_eq!(closed.len(), STATE_DIM);
        let ids = entity_ids(&obs);
        assert_eq!(ids.len(), SLOTS);
        assert!(ids[BASE_SLOTS..].iter().all(|&id| id == cabinet.entity), "{ids:?}");
        for d in 0..MAX_PARTS {
            let want = drawer_handle(&cabinet, d, obs.fixture_qpos[middle - 1 + d] as f64).map(|p| p as f32);
            assert!(part_pos(&closed, d).iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6));
        }
        // Bottom, middle and top handles are 0.1 m apart in height.
        assert!((part_pos(&closed, 1)[2] - part_pos(&closed, 0)[2] - 0.1).abs() < 1e-6);
        // Sliding the middle drawer 0.1 m out moves its handle, and only its handle, with it.
        obs.fixture_qpos[middle] -= 0.1;
        let open = state_vector(&obs);
        assert!((part_pos(&closed, 1)[1] - part_pos(&open, 1)[1] - 0.1).abs() < 1e-5);
        assert_eq!(part_pos(&closed, 0), part_pos(&open, 0));
        assert_eq!(part_pos(&closed, 2), part_pos(&open, 2));
    }

    #[test]
    fn a_scene_without_a_cabinet_has_empty_part_slots() {
        // LIBERO-Object scenes have no cabinet: the part slots sit on the hand, as empty slots do.
        let obs = observation(Suite::Object, 0);
        let state = state_vector(&obs);
        assert!(entity_ids(&obs)[BASE_SLOTS..].iter().all(|&id| id == u32::MAX));
        for k in 0..MAX_PARTS {
            assert_eq!(part_pos(&state, k), obs.eef_pos);
        }
    }
}
