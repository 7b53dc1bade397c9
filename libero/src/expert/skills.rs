//! The expert's skills: the 10 rows of one subgoal (pick and place, carry, drawers, the knob,
//! the door, a push), planned against a kinematic prediction of the hand.

use super::*;

/// Fastest commanded motion (fraction of the 0.05 m/step full scale).
const FAST: f64 = 0.9;
/// Motion close to the object.
const SLOW: f64 = 0.5;
/// Steps the gripper is given to close before the lift.
const CLOSE_STEPS: usize = 6;

pub(super) struct Hand {
    pos: [f64; 3],
    yaw: f64,
    /// Height the hand travels at between places, clear of every fixture.
    travel_z: f64,
    /// The gripper command in force: the last row's, or what the fingers show before any row.
    gripper: f64,
    rows: Vec<[f32; ACTION_DIM]>,
}

impl Hand {
    pub(super) fn new(obs: &Observation, view: &ObsScene<'_>) -> Self {
        let aa = obs.eef_axis_angle.map(|v| v as f64);
        let travel_z = if view.fixtures.is_empty() { 0.26 } else { 0.46 };
        let gripper = if gripper_closed(obs) { 1.0 } else { -1.0 };
        Self {
            pos: obs.eef_pos.map(|v| v as f64),
            yaw: yaw_of(quat_from_axis_angle(aa)),
            travel_z,
            gripper,
            rows: Vec::new(),
        }
    }

    fn full(&self) -> bool {
        self.rows.len() >= CHUNK_LEN
    }

    /// Emits one row moving by `motion` (action units) and turning by `dyaw`.
    fn push(&mut self, motion: [f64; 3], dyaw: f64, gripper: f64) {
        for (p, m) in self.pos.iter_mut().zip(motion) {
            *p += m * POS_SCALE;
        }
        self.yaw += dyaw * ROT_SCALE;
        self.gripper = gripper;
        self.rows.push([motion[0] as f32, motion[1] as f32, motion[2] as f32, 0.0, 0.0, dyaw as f32, gripper as f32]);
    }

    /// One row toward `target`, straight, at most `vmax`.
    fn step_to(&mut self, target: [f64; 3], vmax: f64, dyaw: f64, gripper: f64) {
        let err = [target[0] - self.pos[0], target[1] - self.pos[1], target[2] - self.pos[2]];
        self.push(toward(err, vmax), dyaw, gripper);
    }

    /// One row toward `target` by way of the travel height: up, over, down.
    fn travel_to(&mut self, target: [f64; 3], dyaw: f64, gripper: f64) {
        let dxy = ((target[0] - self.pos[0]).powi(2) + (target[1] - self.pos[1]).powi(2)).sqrt();
        if dxy > 0.02 {
            if self.pos[2] < self.travel_z - 0.03 && dxy > 0.05 {
                // An open gripper closes (for a push, a knob, a door) only once the hand has
                // climbed clear: closed on the way up, the fingers still around the item just
                // set down grip it again and carry it off (seen with the learned actor on both
                // moka pots, whose hand leaves the pot lower than the expert's).
                let gripper = if self.gripper < 0.0 { -1.0 } else { gripper };
                self.step_to([self.pos[0], self.pos[1], self.travel_z], FAST, dyaw, gripper);
            } else {
                let vmax = if dxy > 0.05 { FAST } else { SLOW };
                self.step_to([target[0], target[1], self.pos[2].max(target[2])], vmax, dyaw, gripper);
            }
        } else {
            let vmax = if (self.pos[2] - target[2]).abs() > 0.05 { FAST } else { SLOW };
            self.step_to(target, vmax, dyaw, gripper);
        }
    }

    /// The turn command (one row's) that brings the fingers back square to the table's axes,
    /// which the fixture skills work in. It is computed from the predicted yaw before every row:
    /// a command computed once per chunk and repeated for ten rows turns the hand five times
    /// too far from a quarter turn, and the next chunk turns it back (seen as the learned actor
    /// spinning in front of a drawer, its labels saying the same).
    fn level_yaw(&self) -> f64 {
        (half_turn(-self.yaw) / ROT_SCALE).clamp(-1.0, 1.0)
    }

    fn near(&self, target: [f64; 3], tol: f64) -> bool {
        (0..3).all(|k| (self.pos[k] - target[k]).abs() < tol)
    }

    fn hold(&mut self, gripper: f64) {
        while !self.full() {
            self.push([0.0; 3], 0.0, gripper);
        }
    }

    pub(super) fn finish(mut self) -> [[f32; ACTION_DIM]; CHUNK_LEN] {
        self.hold(self.rows.last().map_or(-1.0, |r| r[ACTION_GRIPPER] as f64));
        let mut out = [NOOP; CHUNK_LEN];
        out.copy_from_slice(&self.rows[..CHUNK_LEN]);
        out
    }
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

/// Hand yaw that puts the fingers across the item's narrow side, nearest the current yaw (the
/// gripper is symmetric, so yaw matters modulo pi).
fn grasp_yaw(item: &ItemState, current: f64) -> f64 {
    let (_, across_y) = item.shape.grasp_half_width();
    let base = match item.shape {
        Shape::Cylinder(..) => return current,
        Shape::Box(_) if across_y => item.yaw + std::f64::consts::FRAC_PI_2,
        Shape::Box(_) => item.yaw,
    };
    current + half_turn(base - current)
}

/// An angle difference folded into (-pi/2, pi/2].
fn half_turn(d: f64) -> f64 {
    let d = wrap_angle(d);
    if d > std::f64::consts::FRAC_PI_2 {
        d - std::f64::consts::PI
    } else if d <= -std::f64::consts::FRAC_PI_2 {
        d + std::f64::consts::PI
    } else {
        d
    }
}

/// Hand height at which the fingers close on the item: fingers low on the item but clear of
/// what it stands on, the palm (0.07 m above the fingertips) clear of the item's top.
fn grasp_hand_z(item: &ItemState) -> f64 {
    let h = item.shape.half_height();
    let (bottom, top) = (item.pos[2] - h, item.pos[2] + h);
    (item.pos[2] - 0.03).max(top - 0.062).max(bottom + 0.011) + FINGERTIP_DROP
}

pub(super) fn pick_place(view: &ObsScene<'_>, hand: &mut Hand, slot: usize, dest: Dest, place: &Place) {
    let obs = view.obs;
    let Some(item) = item_state(obs, slot) else { return };
    let held = holding(obs, hand.pos, &item);
    if held {
        let at_place = placed(view, slot, place);
        return carry(view, hand, &item, dest, at_place);
    }
    if gripper_closed(obs) {
        // Missed or dropped, or still holding a handle: open and back up.
        let z = hand.travel_z.min(hand.pos[2] + 0.15);
        while !hand.full() {
            let p = hand.pos;
            hand.step_to([p[0], p[1], z], FAST, 0.0, -1.0);
        }
        return;
    }
    let target_yaw = grasp_yaw(&item, hand.yaw);
    let grasp = [item.pos[0], item.pos[1], grasp_hand_z(&item)];
    let above = [grasp[0], grasp[1], (grasp[2] + 0.1).max(hand.pos[2].min(hand.travel_z))];
    while !hand.full() {
        let eyaw = target_yaw - hand.yaw;
        let dyaw = (eyaw / ROT_SCALE).clamp(-1.0, 1.0);
        let dxy = ((grasp[0] - hand.pos[0]).powi(2) + (grasp[1] - hand.pos[1]).powi(2)).sqrt();
        if dxy > 0.006 || eyaw.abs() > 0.04 {
            hand.travel_to(if dxy > 0.02 { above } else { [grasp[0], grasp[1], hand.pos[2]] }, dyaw, -1.0);
        } else if hand.pos[2] > grasp[2] + 0.004 {
            let vmax = if hand.pos[2] > grasp[2] + 0.05 { FAST } else { SLOW };
            hand.step_to(grasp, vmax, 0.0, -1.0);
        } else {
            for _ in 0..CLOSE_STEPS {
                hand.push([0.0; 3], 0.0, 1.0);
            }
            hand.hold(1.0);
        }
    }
}

/// `at_place`: the item already counts as placed (while still held).
pub(super) fn carry(view: &ObsScene<'_>, hand: &mut Hand, item: &ItemState, dest: Dest, at_place: bool) {
    let h = item.shape.half_height();
    if at_place && item.pos[2] - h <= dest.release_bottom + 0.015 {
        // Down at its place and still in the fingers: let go where it is. Lifting it to
        // re-place it a centimetre closer to the planned spot is what a learned actor, pressing
        // the item down instead, never completes (seen holding the second moka pot on the stove
        // until the episode ran out).
        hand.push([0.0; 3], 0.0, -1.0);
        return retreat(hand, if dest.front_entry { [0.0, -1.0, 0.0] } else { [0.0, 0.0, 1.0] });
    }
    // An item in or on a fixture (a drawer, the cabinet top) first goes up clear of it.
    let clear_of_fixture = view
        .fixtures
        .iter()
        .map(|f| f.bounds())
        .filter(|(b, _)| item.pos[0] > b[0] && item.pos[0] < b[1] && item.pos[1] > b[2] && item.pos[1] < b[3])
        .map(|(_, top)| top + 0.04)
        .fold(0.0, f64::max);
    // Hand height above the item's bottom, fixed while held.
    let above_bottom = hand.pos[2] - (item.pos[2] - h);
    let offset = [hand.pos[0] - item.pos[0], hand.pos[1] - item.pos[1]];
    let base = if hand.travel_z > 0.3 { 0.2 } else { 0.12 };
    let carry_z = (dest.release_bottom + 0.05).max(base).max(clear_of_fixture) + above_bottom;
    let release_z = dest.release_bottom + above_bottom;
    let item_yaw0 = item.yaw;
    let hand_yaw0 = hand.yaw;
    let mut lift_rows = 0usize;
    while !hand.full() {
        // Turn the item toward the heading it must have, while carrying it.
        let dyaw = match dest.yaw {
            Some(want) => {
                let item_yaw = item_yaw0 + (hand.yaw - hand_yaw0);
                (half_turn(want - item_yaw) / ROT_SCALE).clamp(-0.6, 0.6)
            }
            None => 0.0,
        };
        let goal = [dest.xy[0] + offset[0], dest.xy[1] + offset[1]];
        if dest.front_entry {
            let stage = [goal[0], goal[1] - 0.3];
            let high = carry_z.max(MICROWAVE_CEILING + 0.06 + above_bottom);
            let inside_line = (hand.pos[0] - goal[0]).abs() < 0.02 && hand.pos[1] > stage[1] - 0.02;
            if inside_line && hand.pos[2] < release_z + 0.02 {
                if (goal[1] - hand.pos[1]).abs() > 0.01 {
                    hand.step_to([goal[0], goal[1], release_z], SLOW, dyaw, 1.0);
                } else {
                    hand.push([0.0; 3], 0.0, -1.0);
                    retreat(hand, [0.0, -1.0, 0.0]);
                }
            } else if ((hand.pos[0] - stage[0]).powi(2) + (hand.pos[1] - stage[1]).powi(2)).sqrt() < 0.015 {
                hand.step_to([stage[0], stage[1], release_z], FAST, dyaw, 1.0);
            } else if hand.pos[2] < high - 0.02 && (hand.pos[1] < stage[1] - 0.05 || hand.pos[0] < goal[0] - 0.05) {
                lift_rows += 1;
                let p = hand.pos;
                hand.step_to([p[0], p[1], high], (0.2 * lift_rows as f64).min(FAST), dyaw, 1.0);
            } else {
                hand.step_to([stage[0], stage[1], high], FAST, dyaw, 1.0);
            }
            continue;
        }
        let exy = [goal[0] - hand.pos[0], goal[1] - hand.pos[1]];
        let dist = (exy[0] * exy[0] + exy[1] * exy[1]).sqrt();
        let yaw_ok = dyaw.abs() < 0.05;
        if dist > 0.012 || !yaw_ok {
            if hand.pos[2] < carry_z - 0.01 {
                // Ramp the lift up, so the grip is not jerked out of the fingers.
                lift_rows += 1;
                let p = hand.pos;
                hand.step_to([p[0], p[1], carry_z + 0.01], (0.2 * lift_rows as f64).min(FAST), dyaw, 1.0);
            } else {
                // Never lower the item on the way: it may start up on a fixture, whose edge it
                // would catch. Lowering happens over the destination.
                let z = carry_z.max(hand.pos[2]);
                hand.step_to([goal[0], goal[1], z], FAST, dyaw, 1.0);
            }
        } else if hand.pos[2] > release_z + 0.005 {
            hand.step_to([goal[0], goal[1], release_z], SLOW, 0.0, 1.0);
        } else {
            hand.push([0.0; 3], 0.0, -1.0);
            retreat(hand, [0.0, 0.0, 1.0]);
        }
    }
}

/// After letting go: two rows of opening in place, then away along `dir` with the gripper open.
fn retreat(hand: &mut Hand, dir: [f64; 3]) {
    for _ in 0..2 {
        if !hand.full() {
            hand.push([0.0; 3], 0.0, -1.0);
        }
    }
    while !hand.full() {
        hand.push(dir.map(|d| d * SLOW), 0.0, -1.0);
    }
}

/// Opens (pulls by the handle) or closes (pushes the face of) a cabinet drawer.
pub(super) fn drawer_skill(view: &ObsScene<'_>, hand: &mut Hand, f: &Fixture, drawer: usize, open: bool) {
    let obs = view.obs;
    let slide = view.joint(&drawer_joint(f, drawer)).unwrap_or(0.0);
    let handle = drawer_handle(f, drawer, slide);
    // Fingertips 1 cm below the handle's centre: the fingers cover it, the palm stays between the
    // handles of this drawer and the one above.
    let grip_z = handle[2] - 0.01 + FINGERTIP_DROP;
    if open {
        let at_handle = hand.near([handle[0], handle[1], grip_z], 0.015);
        let stage = [handle[0], handle[1] - 0.1, grip_z];
        if gripper_closed(obs) && at_handle {
            // Pull: the hand goes where the handle will be when the drawer is open.
            let target = [handle[0], f.pos[1] - CABINET_HALF[1] + DRAWER_OPEN - HANDLE_OFFSET - 0.005, grip_z];
            while !hand.full() {
                hand.step_to(target, 0.4, 0.0, 1.0);
            }
        } else if gripper_closed(obs) {
            // Holding nothing useful: let go and back off.
            while !hand.full() {
                let p = hand.pos;
                hand.step_to([p[0], p[1] - 0.05, p[2] + 0.05], SLOW, 0.0, -1.0);
            }
        } else {
            while !hand.full() {
                let dyaw = hand.level_yaw();
                // On the line in front of the handle, anywhere between the staging point and it.
                let in_front = hand.pos[1] > stage[1] - 0.01
                    && hand.pos[1] < handle[1] + 0.01
                    && (hand.pos[2] - grip_z).abs() < 0.01;
                if hand.near([handle[0], handle[1], grip_z], 0.006) {
                    for _ in 0..CLOSE_STEPS {
                        hand.push([0.0; 3], 0.0, 1.0);
                    }
                    hand.hold(1.0);
                } else if in_front && (hand.pos[0] - handle[0]).abs() < 0.01 {
                    hand.step_to([handle[0], handle[1], grip_z], SLOW, dyaw, -1.0);
                } else {
                    hand.travel_to(stage, dyaw, -1.0);
                }
            }
        }
    } else {
        // Push the handle (and with it the face) in with the closed gripper, from the front.
        let push_z = handle[2] - 0.02 + FINGERTIP_DROP;
        let contact_y = handle[1] - HANDLE_DEPTH / 2.0 - 0.014;
        let stage = [handle[0], contact_y - 0.06, push_z];
        while !hand.full() {
            let dyaw = hand.level_yaw();
            let lined_up = (hand.pos[0] - handle[0]).abs() < 0.01 && (hand.pos[2] - push_z).abs() < 0.01;
            if lined_up && hand.pos[1] > stage[1] - 0.01 {
                let closed_contact_y = f.pos[1] - CABINET_HALF[1] + crate::scene::DRAWER_CLOSED_STOP
                    - HANDLE_OFFSET
                    - HANDLE_DEPTH / 2.0
                    - 0.014;
                hand.step_to([handle[0], closed_contact_y + 0.012, push_z], SLOW, 0.0, 1.0);
            } else {
                hand.travel_to(stage, dyaw, 1.0);
            }
        }
    }
}

/// Turns the stove's knob by pushing its lever tip sideways with the closed gripper.
pub(super) fn knob_skill(view: &ObsScene<'_>, hand: &mut Hand, f: &Fixture) {
    let knob = [f.pos[0] + KNOB_POS[0], f.pos[1] + KNOB_POS[1], KNOB_POS[2]];
    let push_z = STOVE_TOP + 0.012 + FINGERTIP_DROP;
    let line_y = knob[1] - KNOB_LEVER * 0.7;
    let start = [knob[0] - 0.035, line_y, push_z];
    let end = [knob[0] + 0.07, line_y, push_z];
    let _ = view;
    while !hand.full() {
        let dyaw = hand.level_yaw();
        let on_line = (hand.pos[1] - line_y).abs() < 0.01 && (hand.pos[2] - push_z).abs() < 0.01;
        if on_line && hand.pos[0] > start[0] - 0.01 {
            hand.step_to(end, SLOW, 0.0, 1.0);
        } else {
            hand.travel_to(start, dyaw, 1.0);
        }
    }
}

/// Closes the microwave door by pushing its outer face along its arc with the closed gripper.
pub(super) fn door_skill(view: &ObsScene<'_>, hand: &mut Hand, f: &Fixture) {
    let angle = view.joint(&format!("{}_door", f.instance)).unwrap_or(0.0);
    let hinge = [f.pos[0] - MICROWAVE_HALF[0], f.pos[1] - MICROWAVE_HALF[1] - 0.009];
    let r = MICROWAVE_DOOR * 0.7;
    let z = 0.06 + FINGERTIP_DROP;
    // Point on the door at radius r, and the door's outer normal, at angle a.
    let at = |a: f64, standoff: f64| -> [f64; 3] {
        let (d, n) = ([a.cos(), a.sin()], [a.sin(), -a.cos()]);
        [hinge[0] + r * d[0] + standoff * n[0], hinge[1] + r * d[1] + standoff * n[1], z]
    };
    let contact = at(angle, 0.022);
    let stage = at(angle, 0.08);
    while !hand.full() {
        let dyaw = hand.level_yaw();
        let d_contact = ((hand.pos[0] - contact[0]).powi(2) + (hand.pos[1] - contact[1]).powi(2)).sqrt();
        let low = (hand.pos[2] - z).abs() < 0.015;
        if low && d_contact < 0.05 {
            // Lead the door along its arc, pressing into its face.
            let target = at((angle + 0.35).min(0.08), 0.012);
            hand.step_to(target, SLOW, 0.0, 1.0);
        } else if low && hand.near(stage, 0.015) {
            hand.step_to(contact, SLOW, 0.0, 1.0);
        } else {
            hand.travel_to(stage, dyaw, 1.0);
        }
    }
}

/// Pushes an object too wide to grasp (the plate) toward `target` with the closed gripper.
pub(super) fn push_skill(obs: &Observation, hand: &mut Hand, slot: usize, target: [f64; 2]) {
    let Some(item) = obs.entities().get(slot) else { return };
    let p = item.pos.map(|v| v as f64);
    let r = object_spec(item.entity).map_or(0.07, |s| s.shape.footprint_radius());
    let d = [target[0] - p[0], target[1] - p[1]];
    let dist = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-6);
    let u = [d[0] / dist, d[1] / dist];
    let z = 0.004 + FINGERTIP_DROP;
    let behind = [p[0] - u[0] * (r + 0.02), p[1] - u[1] * (r + 0.02), z];
    while !hand.full() {
        let dyaw = hand.level_yaw();
        // At the push height or below it: a hand pressed lower than the expert's (seen with the
        // learned actor, 4 cm down against the plate's rim) pushes on, rising as it goes, where
        // a two-sided test labelled it "climb to the travel height and come round again" one
        // centimetre from "push", and the actor, between the two, crept.
        let low = hand.pos[2] < z + 0.01;
        // On the line behind the object, within a few cm of it (or already touching its rim).
        let rel = [hand.pos[0] - p[0], hand.pos[1] - p[1]];
        let along = rel[0] * u[0] + rel[1] * u[1];
        let across = (rel[0] * -u[1] + rel[1] * u[0]).abs();
        if low && across < 0.02 && along < -r + 0.025 && along > -r - 0.05 {
            let goal = [target[0] - u[0] * (r + 0.012), target[1] - u[1] * (r + 0.012), z];
            hand.step_to(goal, 0.35, 0.0, 1.0);
        } else {
            hand.travel_to(behind, dyaw, 1.0);
        }
    }
}
