//! Scripted experts: plan an action chunk from an observation, using privileged state.
//!
//! Planning is stateless: the phase (approach, grasp, carry, release) is read off the observation
//! at every chunk boundary, then the 10 rows are planned against a kinematic prediction of the hand,
//! so a chunk that went wrong (a slip, a miss) is recovered from at the next boundary.

use crate::env::{POS_SCALE, ROT_SCALE};
use crate::rotation::{quat_from_axis_angle, wrap_angle, yaw_of};
use crate::scene::{object_spec, Shape, BASKET_HEIGHT, FINGERTIP_DROP, FINGER_OPEN};
use crate::suite::{self, GoalPredicate, Suite};
use ipc_schema::entity::EntityId;
use ipc_schema::messages::{Observation, ACTION_DIM, CHUNK_LEN};

/// Height of the hand while travelling: fingertips clear every object and the basket.
const TRAVEL_Z: f64 = 0.26;
/// Fastest commanded motion (fraction of the 0.05 m/step full scale).
const FAST: f64 = 0.9;
/// Motion close to the object.
const SLOW: f64 = 0.5;
/// Steps the gripper is given to close before the lift.
const CLOSE_STEPS: usize = 6;

/// Where a scene item is, read from an observation slot.
#[derive(Debug, Clone, Copy)]
pub struct ItemState {
    pub pos: [f64; 3],
    pub yaw: f64,
    pub shape: Shape,
}

pub fn item_state(obs: &Observation, slot: usize) -> Option<ItemState> {
    let e = obs.entities().get(slot)?;
    let q = e.quat.map(|v| v as f64);
    let shape = object_spec(e.entity).map(|s| s.shape)?;
    Some(ItemState {
        pos: e.pos.map(|v| v as f64),
        yaw: yaw_of(q),
        shape,
    })
}

/// The slot of an observation holding entity `id` (instance `instance`).
pub fn slot_of(obs: &Observation, id: EntityId, instance: u32) -> Option<usize> {
    obs.entities()
        .iter()
        .position(|e| e.entity == id && e.instance == instance)
}

/// The (target, container) slots the task's goal asks for, for LIBERO-Object's `In` goals.
pub fn goal_slots(obs: &Observation) -> Option<(usize, usize)> {
    let suite = Suite::from_wire(obs.suite)?;
    let task = suite::task(suite, obs.task).ok()?;
    let GoalPredicate::In(a, region) = task.goal.first()? else {
        return None;
    };
    let container = region.strip_suffix("_contain_region").unwrap_or(region);
    let find = |instance: &str| {
        let item = task.objects.iter().find(|o| o.instance == instance)?;
        slot_of(obs, item.entity, item.instance_index)
    };
    Some((find(a)?, find(container)?))
}

/// The expert for the observation's task: picks the goal's object and places it in the basket.
/// Holds still (gripper open) when the task is not one it knows.
pub fn expert_chunk(obs: &Observation) -> [[f32; ACTION_DIM]; CHUNK_LEN] {
    match goal_slots(obs) {
        Some((target, container)) => pick_and_place_chunk(obs, target, container),
        None => [crate::env::NOOP; CHUNK_LEN],
    }
}

/// Whether the hand of `obs` holds the item in slot `slot` (see [`holding`]).
pub fn holds_slot(obs: &Observation, slot: usize) -> bool {
    item_state(obs, slot).is_some_and(|item| holding(obs, obs.eef_pos.map(|v| v as f64), &item))
}

/// Whether the hand holds the item: both fingers closed on something as wide as the item, with
/// the item between them.
pub fn holding(obs: &Observation, hand: [f64; 3], item: &ItemState) -> bool {
    let (half_w, _) = item.shape.grasp_half_width();
    let opening = (obs.gripper[0] + obs.gripper[1]) as f64;
    let closed_on_it = opening < 2.0 * FINGER_OPEN - 0.01 && (opening - 2.0 * half_w).abs() < 0.015;
    let dxy = ((item.pos[0] - hand[0]).powi(2) + (item.pos[1] - hand[1]).powi(2)).sqrt();
    let dz = hand[2] - item.pos[2];
    closed_on_it && dxy < 0.025 && dz > 0.0 && dz < FINGERTIP_DROP + item.shape.half_height()
}

/// Hand yaw that puts the fingers across the item's narrow side, nearest the current yaw (the
/// gripper is symmetric, so yaw matters modulo pi).
fn grasp_yaw(item: &ItemState, current: f64) -> f64 {
    let (_, across_y) = item.shape.grasp_half_width();
    let base = match item.shape {
        Shape::Cylinder(..) => return current,
        Shape::Box(_) if across_y => item.yaw + std::f64::consts::FRAC_PI_2,
        Shape::Box(_) => item.yaw,
    };
    let d = wrap_angle(base - current);
    let d = if d > std::f64::consts::FRAC_PI_2 {
        d - std::f64::consts::PI
    } else if d < -std::f64::consts::FRAC_PI_2 {
        d + std::f64::consts::PI
    } else {
        d
    };
    current + d
}

/// Hand height at which the fingers close on the item: fingers low on the item, but the palm
/// (0.07 m above the fingertips) kept clear of the item's top.
fn grasp_hand_z(item: &ItemState) -> f64 {
    let top = item.pos[2] + item.shape.half_height();
    (item.pos[2] - 0.03).max(top - 0.062).max(0.006) + FINGERTIP_DROP
}

/// Action (in [-1, 1] units) moving the hand by `err` metres, capped at `vmax`, direction kept.
fn toward(err: [f64; 3], vmax: f64) -> [f64; 3] {
    let a = err.map(|e| e / POS_SCALE);
    let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    if n > vmax {
        a.map(|v| v * vmax / n)
    } else {
        a
    }
}

/// Plans 10 rows that bring the item in slot `target` into the container in slot `container`.
pub fn pick_and_place_chunk(
    obs: &Observation,
    target: usize,
    container: usize,
) -> [[f32; ACTION_DIM]; CHUNK_LEN] {
    let mut rows = [crate::env::NOOP; CHUNK_LEN];
    let (Some(item), Some(basket)) = (item_state(obs, target), obs.entities().get(container))
    else {
        return rows;
    };
    let basket = basket.pos.map(|v| v as f64);
    let mut hand = obs.eef_pos.map(|v| v as f64);
    let aa = obs.eef_axis_angle.map(|v| v as f64);
    let mut yaw = yaw_of(quat_from_axis_angle(aa));
    let held = holding(obs, hand, &item);
    // Hand minus item, fixed while held.
    let offset = [
        hand[0] - item.pos[0],
        hand[1] - item.pos[1],
        hand[2] - item.pos[2],
    ];
    let gripper_closed = ((obs.gripper[0] + obs.gripper[1]) as f64) < 2.0 * FINGER_OPEN - 0.01;
    let mut closing_for = 0usize;
    let mut lift_rows = 0usize;
    let target_yaw = grasp_yaw(&item, yaw);
    let grasp_z = grasp_hand_z(&item);

    for row in rows.iter_mut() {
        let mut motion = [0.0; 3];
        let mut dyaw = 0.0;
        let gripper;
        if held {
            // Carry: up to a height where the item's bottom clears the rim, over, then let go.
            let lift_z = (BASKET_HEIGHT + 0.05) + offset[2] + item.shape.half_height();
            let release_z = (BASKET_HEIGHT + 0.015) + offset[2] + item.shape.half_height();
            let goal_xy = [basket[0] + offset[0], basket[1] + offset[1]];
            let exy = [goal_xy[0] - hand[0], goal_xy[1] - hand[1]];
            let dist = (exy[0] * exy[0] + exy[1] * exy[1]).sqrt();
            if dist > 0.012 {
                if hand[2] < lift_z - 0.01 {
                    // Ramp the lift up, so the grip is not jerked out of the fingers.
                    lift_rows += 1;
                    let vmax = (0.2 * lift_rows as f64).min(FAST);
                    motion = toward([0.0, 0.0, lift_z + 0.01 - hand[2]], vmax);
                } else {
                    motion = toward([exy[0], exy[1], lift_z - hand[2]], FAST);
                }
                gripper = 1.0;
            } else if hand[2] > release_z + 0.005 {
                motion = toward([exy[0], exy[1], release_z - hand[2]], SLOW);
                gripper = 1.0;
            } else {
                gripper = -1.0;
            }
        } else if gripper_closed && closing_for == 0 {
            // Missed or dropped: open and back up to travel height.
            motion = toward([0.0, 0.0, TRAVEL_Z - hand[2]], FAST);
            gripper = -1.0;
        } else if closing_for > 0 {
            closing_for += 1;
            gripper = 1.0;
        } else {
            let exy = [item.pos[0] - hand[0], item.pos[1] - hand[1]];
            let dist = (exy[0] * exy[0] + exy[1] * exy[1]).sqrt();
            let eyaw = target_yaw - yaw;
            dyaw = (eyaw / ROT_SCALE).clamp(-1.0, 1.0);
            if dist > 0.006 || eyaw.abs() > 0.04 {
                // Approach from above: first up if low and far, then over the item.
                let ez = if dist > 0.03 {
                    TRAVEL_Z - hand[2]
                } else {
                    (TRAVEL_Z.min(hand[2])) - hand[2]
                };
                let vmax = if dist > 0.05 { FAST } else { SLOW };
                if dist > 0.03 && hand[2] < TRAVEL_Z - 0.05 {
                    motion = toward([0.0, 0.0, ez], FAST);
                } else {
                    motion = toward([exy[0], exy[1], ez], vmax);
                }
                gripper = -1.0;
            } else if hand[2] > grasp_z + 0.004 {
                let vmax = if hand[2] > grasp_z + 0.05 { FAST } else { SLOW };
                motion = toward([exy[0], exy[1], grasp_z - hand[2]], vmax);
                gripper = -1.0;
            } else {
                closing_for = 1;
                gripper = 1.0;
            }
        }
        for k in 0..3 {
            hand[k] += motion[k] * POS_SCALE;
        }
        yaw += dyaw * ROT_SCALE;
        *row = [
            motion[0] as f32,
            motion[1] as f32,
            motion[2] as f32,
            0.0,
            0.0,
            dyaw as f32,
            gripper as f32,
        ];
        if closing_for > CLOSE_STEPS {
            break;
        }
    }
    // Rows after the gripper closed keep it closed and the hand still.
    if let Some(last_close) = rows.iter().rposition(|r| r[6] > 0.0) {
        if !held {
            for r in rows.iter_mut().skip(last_close + 1) {
                *r = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
            }
        }
    }
    rows
}
