//! A scripted expert for the real LIBERO's pick-and-place goals, reading privileged state (the
//! goal's bodies and sites, their collision geometry) and acting through LIBERO's 7-d action, as a
//! policy would: for each `In`, `On` check of the goal in turn it moves above the object, descends
//! to a grasp height set by the object's bounding box, closes, lifts, carries it over the target,
//! lowers it and lets go. Goals with joint checks (drawers, doors, knobs) are not scripted yet.

use crate::real_env::RealEnv;
use cotbus_libero::real::ResolvedCheck;
use ipc_schema::messages::ACTION_DIM;

/// Where an object is to go.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Target {
    /// A region site (its position is the region's centre) and its half height.
    Site(usize, f64),
    /// Another object's body.
    Body(usize),
}

/// One pick-and-place of the goal.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Move {
    object: usize,
    target: Target,
}

/// The phases of one move.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Above,
    Descend,
    Close,
    Lift,
    Carry,
    Lower,
    Release,
    Retreat,
}

/// Why the expert cannot script a task.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ExpertError {
    #[error("the goal has a joint check (a drawer, door or knob), which the real-world expert does not script yet")]
    Articulation,
    #[error("the goal has no pick-and-place check")]
    NothingToMove,
}

/// The expert's state over one episode.
#[derive(Debug, Clone)]
pub struct RealExpert {
    moves: Vec<Move>,
    current: usize,
    phase: Phase,
    /// Steps spent in the phase.
    steps: u32,
    /// The grasp's height above the object's lowest point, fixed at the grasp.
    grasp_offset: f64,
    /// The end effector's height one step ago (a descent that stops has met something).
    last_z: f64,
    /// The height the held object travels at, and where it was lifted from.
    travel_z: f64,
    lift_xy: [f64; 2],
    /// The hand's offset from the object's centre at the grasp.
    hold_xy: [f64; 2],
}

/// Clearance above the highest thing on the way (m).
const CLEARANCE: f64 = 0.12;
/// How close a waypoint counts as reached (m).
const REACHED: f64 = 0.01;
/// Half the width the open fingers take (m): anything wider is taken by its rim.
const MAX_GRASP_HALF_WIDTH: f64 = 0.035;
/// How far above the target's top the object's bottom is let go (m).
const RELEASE_HEIGHT: f64 = 0.08;
/// The most steps a phase may take before the expert moves on.
const PHASE_BUDGET: u32 = 60;

impl RealExpert {
    /// The expert for `env`'s goal.
    pub fn new(env: &RealEnv) -> Result<Self, ExpertError> {
        let mut moves = Vec::new();
        for c in env.goal_checks() {
            match *c {
                ResolvedCheck::InSite { body, site, size } | ResolvedCheck::OnSite { body, site, size, .. } => {
                    moves.push(Move { object: body, target: Target::Site(site, size[2].abs()) })
                }
                ResolvedCheck::OnObject { top, base, .. } => {
                    moves.push(Move { object: top, target: Target::Body(base) })
                }
                ResolvedCheck::Joints { .. } => return Err(ExpertError::Articulation),
                ResolvedCheck::Always => {}
            }
        }
        if moves.is_empty() {
            return Err(ExpertError::NothingToMove);
        }
        Ok(Self {
            moves,
            current: 0,
            phase: Phase::Above,
            steps: 0,
            grasp_offset: 0.0,
            last_z: f64::NAN,
            travel_z: 0.0,
            lift_xy: [0.0; 2],
            hold_xy: [0.0; 2],
        })
    }

    /// The next action.
    pub fn act(&mut self, env: &RealEnv) -> [f32; ACTION_DIM] {
        let Some(&m) = self.moves.get(self.current) else {
            return [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
        };
        let eef = env.eef_pos();
        let (lo, hi) = env.body_box(m.object);
        let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
        let height = hi[2] - lo[2];
        // An object wider than the open fingers (a bowl) is taken by its rim: the fingers close
        // across the wall, on the side they already point to.
        let (half, _) = env.body_footprint(m.object);
        let rim = half[0].min(half[1]) > MAX_GRASP_HALF_WIDTH;
        let grasp_xy = if rim {
            let (f, r) = (env.finger_axis(), half[0].min(half[1]) - 0.012);
            [centre[0] + r * f[0], centre[1] + r * f[1]]
        } else {
            centre
        };
        let grasp_z = if rim { hi[2] - 0.015 } else { (lo[2] + 0.5 * height).max(hi[2] - 0.03).max(lo[2] + 0.015) };
        let (target_xy, target_top) = match m.target {
            Target::Site(s, half_height) => {
                let p = env.site_pos(s);
                ([p[0], p[1]], p[2] + half_height)
            }
            Target::Body(b) => {
                let (tl, th) = env.body_box(b);
                ([(tl[0] + th[0]) / 2.0, (tl[1] + th[1]) / 2.0], th[2])
            }
        };
        // Once held, the object rises with the hand: the travel height is fixed at the grasp.
        if self.phase != Phase::Lift && self.phase != Phase::Carry && self.phase != Phase::Lower {
            self.travel_z = hi[2].max(target_top + height) + CLEARANCE;
            self.lift_xy = [eef[0], eef[1]];
        }
        let travel_z = self.travel_z;
        let (goal, grip, done) = match self.phase {
            Phase::Above => {
                let g = [grasp_xy[0], grasp_xy[1], hi[2] + CLEARANCE * 0.6];
                (g, -1.0, dist(eef, g) < REACHED)
            }
            Phase::Descend => {
                let g = [grasp_xy[0], grasp_xy[1], grasp_z];
                let stalled = self.steps > 3 && (self.last_z - eef[2]).abs() < 0.0005;
                (g, -1.0, dist(eef, g) < REACHED * 0.6 || stalled)
            }
            Phase::Close => ([eef[0], eef[1], eef[2]], 1.0, self.steps >= 12),
            Phase::Lift => {
                let g = [self.lift_xy[0], self.lift_xy[1], travel_z];
                (g, 1.0, (eef[2] - travel_z).abs() < REACHED * 2.0)
            }
            Phase::Carry => {
                let g = [target_xy[0] + self.hold_xy[0], target_xy[1] + self.hold_xy[1], travel_z];
                (g, 1.0, dist(eef, g) < REACHED * 1.5)
            }
            Phase::Lower => {
                let g = [
                    target_xy[0] + self.hold_xy[0],
                    target_xy[1] + self.hold_xy[1],
                    target_top + self.grasp_offset + RELEASE_HEIGHT,
                ];
                let stalled = self.steps > 3 && (self.last_z - eef[2]).abs() < 0.0005;
                (g, 1.0, dist(eef, g) < REACHED * 1.5 || stalled)
            }
            Phase::Release => ([eef[0], eef[1], eef[2]], -1.0, self.steps >= 10),
            Phase::Retreat => {
                let g = [eef[0], eef[1], travel_z];
                (g, -1.0, self.steps >= 8)
            }
        };
        if self.phase == Phase::Descend {
            // Where the hand holds the object: its centre goes over the target, not the hand.
            self.grasp_offset = eef[2] - lo[2];
            self.hold_xy = [eef[0] - centre[0], eef[1] - centre[1]];
        }
        // Line the fingers up with the object's narrow side while above it and on the way down.
        let yaw =
            if !rim && matches!(self.phase, Phase::Above | Phase::Descend) { grasp_yaw(env, m.object) } else { 0.0 };
        self.last_z = eef[2];
        self.steps += 1;
        if done || self.steps >= PHASE_BUDGET {
            self.advance();
        }
        let mut a = [0.0f32; ACTION_DIM];
        for k in 0..3 {
            a[k] = ((goal[k] - eef[k]) / 0.05 * 0.8).clamp(-1.0, 1.0) as f32;
        }
        a[5] = (yaw / 0.5 * 0.8).clamp(-1.0, 1.0) as f32;
        a[6] = grip;
        a
    }

    /// Where it is in its script (move, phase, steps in it) and the moved object's box.
    pub fn describe(&self, env: &RealEnv) -> String {
        let held = self.moves.get(self.current).map(|m| env.body_box(m.object));
        format!("move {} {:?} step {} object {held:.3?}", self.current, self.phase, self.steps)
    }

    fn advance(&mut self) {
        self.steps = 0;
        self.phase = match self.phase {
            Phase::Above => Phase::Descend,
            Phase::Descend => Phase::Close,
            Phase::Close => Phase::Lift,
            Phase::Lift => Phase::Carry,
            Phase::Carry => Phase::Lower,
            Phase::Lower => Phase::Release,
            Phase::Release => Phase::Retreat,
            Phase::Retreat => {
                self.current += 1;
                Phase::Above
            }
        };
    }
}

/// The turn about world z (rad, within a quarter turn either way) that lines the fingers' closing
/// direction up with the object's narrow horizontal side; none for a round or square footprint.
fn grasp_yaw(env: &RealEnv, object: usize) -> f64 {
    let (half, axes) = env.body_footprint(object);
    let (small, large) = (half[0].min(half[1]), half[0].max(half[1]));
    if large < small * 1.15 {
        return 0.0;
    }
    let u = if half[0] < half[1] { axes[0] } else { axes[1] };
    let f = env.finger_axis();
    let mut angle = (f[0] * u[1] - f[1] * u[0]).atan2(f[0] * u[0] + f[1] * u[1]);
    if angle > std::f64::consts::FRAC_PI_2 {
        angle -= std::f64::consts::PI;
    } else if angle < -std::f64::consts::FRAC_PI_2 {
        angle += std::f64::consts::PI;
    }
    angle
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}
