//! The observation as the learned models read it: proprioception and one feature row per object
//! and fixture slot, plus the slots' entity ids.

use cotbus_simulator::rotation::{quat_from_axis_angle, yaw_of};
use cotbus_simulator::scene::scene_fixtures;
use cotbus_simulator::{suite, Suite};
use ipc_schema::messages::{Observation, MAX_ENTITIES, MAX_FIXTURE_JOINTS};

/// Fixture slots after the object slots (no scene has more than three fixtures).
pub const MAX_FIXTURES: usize = 4;
/// Slots the learned models see: the observation's objects, then the scene's fixtures.
pub const SLOTS: usize = MAX_ENTITIES + MAX_FIXTURES;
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
        for k in 0..3 {
            v.push((pos[k] - obs.eef_pos[k]) / REL_SCALE);
        }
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
    let fixtures = fixtures_of(obs);
    for k in 0..MAX_FIXTURES {
        match fixtures.get(k) {
            Some(&(_, xy)) => slot([xy[0], xy[1], 0.0], 0.0),
            None => slot(obs.eef_pos, hand_yaw),
        }
    }
    v
}

/// The scene's fixtures (entity, floor position) for the observation's task.
fn fixtures_of(obs: &Observation) -> Vec<(u32, [f32; 2])> {
    let Some(task) = Suite::from_wire(obs.suite).and_then(|s| suite::task(s, obs.task).ok()) else { return vec![] };
    scene_fixtures(task).iter().map(|f| (f.entity, f.pos.map(|p| p as f32))).collect()
}

/// Entity ids of the [`SLOTS`]: the observation's objects, then the fixtures, `u32::MAX` for none.
pub fn entity_ids(obs: &Observation) -> Vec<u32> {
    let mut ids: Vec<u32> = (0..MAX_ENTITIES).map(|k| obs.entities().get(k).map_or(u32::MAX, |e| e.entity)).collect();
    let fixtures = fixtures_of(obs);
    ids.extend((0..MAX_FIXTURES).map(|k| fixtures.get(k).map_or(u32::MAX, |f| f.0)));
    ids
}
