//! A task's MuJoCo world driven with LIBERO's action semantics.

use cotbus_libero::layout::{initial_layout, Layout};
use cotbus_libero::predicate;
use cotbus_libero::rotation::{axis_angle_from_quat, normalize, quat_from_axis_angle, quat_from_yaw, quat_mul};
use cotbus_libero::scene::{self, FINGER_OPEN, SUBSTEPS};
use cotbus_libero::suite::Task;
use ipc_schema::messages::{EntityPose, Observation, ACTION_DIM, MAX_ENTITIES};
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::MjtJoint;
use mujoco_rs::wrappers::mj_model::MjtObjBase as MjtObj;
use std::sync::Arc;

pub use cotbus_libero::action::{NOOP, POS_SCALE, ROT_SCALE, SETTLE_STEPS};
/// Where the hand starts.
pub const HOME: [f64; 3] = [0.0, -0.2, 0.3];
/// The hand stays inside this box (x, y, z ranges), so no action can fling it away.
const WORKSPACE: [(f64, f64); 3] = [(-0.5, 0.5), (-0.5, 0.5), (0.0, 0.7)];

/// Errors of building or stepping a world.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error(transparent)]
    Scene(#[from] scene::SceneError),
    #[error("MuJoCo refused the scene {name}: {message}")]
    Model { name: String, message: String },
    #[error("scene {name} lacks {what}")]
    Missing { name: String, what: String },
    #[error("cannot read scene file {path}: {message}")]
    Read { path: String, message: String },
    #[error("scene {name}: joint {joint} must be {expected} on body {body}, but is {found}")]
    Joint { name: String, joint: String, body: String, expected: &'static str, found: String },
}

/// What a joint of the scene must be, for the addresses the world reads through it to exist.
#[derive(Debug, Clone, Copy, PartialEq)]
enum JointKind {
    /// 7 qpos (position, quaternion): the items and the hand.
    Free,
    /// 1 qpos: fingers, drawers, doors, knobs.
    SlideOrHinge,
}

impl JointKind {
    fn accepts(self, t: MjtJoint) -> bool {
        match self {
            Self::Free => t == MjtJoint::mjJNT_FREE,
            Self::SlideOrHinge => matches!(t, MjtJoint::mjJNT_SLIDE | MjtJoint::mjJNT_HINGE),
        }
    }

    fn name(self) -> &'static str {
        match self {
            Self::Free => "a free joint",
            Self::SlideOrHinge => "a slide or hinge joint",
        }
    }
}

/// The qpos address of joint `joint`, checked to exist, to be of `kind` and (when `body` is given)
/// to move that body: a scene a user edited gets an error naming the joint, never an index past
/// the state vector.
fn checked_joint(
    model: &MjModel,
    scene: &str,
    joint: &str,
    kind: JointKind,
    body: Option<(usize, &str)>,
) -> Result<usize, EnvError> {
    let id = model
        .name_to_id(MjtObj::mjOBJ_JOINT, joint)
        .ok_or_else(|| EnvError::Missing { name: scene.to_string(), what: format!("joint {joint}") })?;
    let t = model.jnt_type()[id];
    let on = model.jnt_bodyid()[id] as usize;
    let wrong_body = body.is_some_and(|(b, _)| b != on);
    if !kind.accepts(t) || wrong_body {
        let body_name = body.map_or("its body".to_string(), |(_, n)| n.to_string());
        let found = if wrong_body { format!("{t:?} on body id {on}") } else { format!("{t:?}") };
        return Err(EnvError::Joint {
            name: scene.to_string(),
            joint: joint.to_string(),
            body: body_name,
            expected: kind.name(),
            found,
        });
    }
    Ok(model.jnt_qposadr()[id] as usize)
}

/// Body and joint addresses of one scene item.
#[derive(Debug, Clone)]
struct ItemIndex {
    body: usize,
    qpos_adr: usize,
}

/// One task's world.
pub struct Env {
    task: Task,
    data: MjData<Arc<MjModel>>,
    items: Vec<ItemIndex>,
    geom_body: Vec<usize>,
    finger_qpos: [usize; 2],
    /// Articulated fixture joints (name, qpos address), in `Observation::fixture_qpos` order.
    fixture_joints: Vec<(String, usize)>,
    fixtures: Vec<scene::Fixture>,
    /// Body ids of the fixtures (and of their moving parts, for contact checks), per fixture.
    fixture_bodies: Vec<Vec<usize>>,
    hand_qpos: usize,
    hand_body: usize,
    target_pos: [f64; 3],
    target_quat: [f64; 4],
    gripper_ctrl: f64,
    step: u32,
}

impl Env {
    /// Builds the world of `task` from the scene the project writes for it.
    pub fn new(task: &Task) -> Result<Self, EnvError> {
        let xml = scene::task_mjcf(task)?;
        Self::from_mjcf(task, &xml, &format!("{} task {}", task.suite, task.index))
    }

    /// Builds the world of `task` from an MJCF file (a scene a user wrote or edited).
    pub fn from_file(task: &Task, path: &std::path::Path) -> Result<Self, EnvError> {
        let xml = std::fs::read_to_string(path)
            .map_err(|e| EnvError::Read { path: path.display().to_string(), message: e.to_string() })?;
        Self::from_mjcf(task, &xml, &path.display().to_string())
    }

    /// Size of the model: (bodies, geoms, degrees of freedom).
    pub fn model_size(&self) -> (usize, usize, usize) {
        let m = self.data.model().ffi();
        (m.nbody as usize, m.ngeom as usize, m.nv as usize)
    }

    /// The MuJoCo state, for the renderer.
    pub fn data_mut(&mut self) -> &mut MjData<Arc<MjModel>> {
        &mut self.data
    }

    /// Builds the world of `task` from MJCF text; `name` identifies it in errors (a file name).
    pub fn from_mjcf(task: &Task, xml: &str, name: &str) -> Result<Self, EnvError> {
        let model = MjModel::from_xml_string(xml)
            .map_err(|e| EnvError::Model { name: name.to_string(), message: e.to_string() })?;
        let model = Arc::new(model);
        let missing = |what: String| EnvError::Missing { name: name.to_string(), what };
        let mut items = Vec::new();
        for item in &task.objects {
            let body = model
                .name_to_id(MjtObj::mjOBJ_BODY, &item.instance)
                .ok_or_else(|| missing(format!("body {}", item.instance)))?;
            let qpos_adr = checked_joint(&model, name, &item.instance, JointKind::Free, Some((body, &item.instance)))?;
            items.push(ItemIndex { body, qpos_adr });
        }
        let finger = |n: &str| checked_joint(&model, name, n, JointKind::SlideOrHinge, None);
        let finger_qpos = [finger("finger_left")?, finger("finger_right")?];
        let hand_body = model.name_to_id(MjtObj::mjOBJ_BODY, "hand").ok_or_else(|| missing("body hand".into()))?;
        let hand_qpos = checked_joint(&model, name, "hand", JointKind::Free, Some((hand_body, "hand")))?;
        // The gripper is driven through actuators 0 and 1 (the two fingers' position servos).
        for (index, finger) in ["finger_left", "finger_right"].into_iter().enumerate() {
            if model.name_to_id(MjtObj::mjOBJ_ACTUATOR, finger) != Some(index) {
                return Err(missing(format!("actuator {index}, the position servo {finger}")));
            }
        }
        if model.name_to_id(MjtObj::mjOBJ_BODY, "hand_target").is_none() || model.ffi().nmocap != 1 {
            return Err(missing("the mocap body hand_target".into()));
        }
        let fixtures = scene::scene_fixtures(task);
        let mut fixture_joints = Vec::new();
        let mut fixture_bodies = Vec::new();
        for f in &fixtures {
            for j in f.joints() {
                let adr = checked_joint(&model, name, &j, JointKind::SlideOrHinge, None)?;
                fixture_joints.push((j, adr));
            }
            let root = model
                .name_to_id(MjtObj::mjOBJ_BODY, &f.instance)
                .ok_or_else(|| missing(format!("body {}", f.instance)))?;
            let parents = model.body_parentid();
            let bodies: Vec<usize> = (0..parents.len()).filter(|&b| b == root || parents[b] as usize == root).collect();
            fixture_bodies.push(bodies);
        }
        if fixture_joints.len() > ipc_schema::messages::MAX_FIXTURE_JOINTS {
            return Err(missing("room for its fixture joints in the observation".into()));
        }
        let geom_body = model.geom_bodyid().iter().map(|&b| b as usize).collect();
        let data = MjData::new(model.clone());
        Ok(Self {
            task: task.clone(),
            data,
            items,
            geom_body,
            finger_qpos,
            fixture_joints,
            fixtures,
            fixture_bodies,
            hand_qpos,
            hand_body,
            target_pos: HOME,
            target_quat: [1.0, 0.0, 0.0, 0.0],
            gripper_ctrl: FINGER_OPEN,
            step: 0,
        })
    }

    /// The task this world runs.
    pub fn task(&self) -> &Task {
        &self.task
    }

    /// Resets to initial state `init_index` and runs the settle steps.
    pub fn reset(&mut self, init_index: u32) {
        let layout = initial_layout(&self.task, init_index);
        self.reset_to(&layout);
    }

    /// Resets to a given layout and runs the settle steps.
    pub fn reset_to(&mut self, layout: &Layout) {
        self.data.reset();
        for (item, (idx, p)) in self.task.objects.iter().zip(self.items.iter().zip(&layout.placements)) {
            let half_h = scene::object_spec(item.entity).map_or(0.0, |s| s.shape.half_height());
            let q = quat_from_yaw(p.yaw);
            let qpos = self.data.qpos_mut();
            qpos[idx.qpos_adr..idx.qpos_adr + 7].copy_from_slice(&[
                p.x,
                p.y,
                p.z + half_h + 0.001,
                q[0],
                q[1],
                q[2],
                q[3],
            ]);
        }
        for (name, adr) in &self.fixture_joints {
            let v = layout.joints.iter().find(|(n, _)| n == name).map_or(0.0, |(_, v)| *v);
            self.data.qpos_mut()[*adr] = v;
        }
        self.target_pos = HOME;
        self.target_quat = [1.0, 0.0, 0.0, 0.0];
        self.gripper_ctrl = FINGER_OPEN;
        self.data.mocap_pos_mut()[0] = HOME;
        self.data.mocap_quat_mut()[0] = self.target_quat;
        let h = self.hand_qpos;
        self.data.qpos_mut()[h..h + 7].copy_from_slice(&[HOME[0], HOME[1], HOME[2], 1.0, 0.0, 0.0, 0.0]);
        for f in self.finger_qpos {
            self.data.qpos_mut()[f] = FINGER_OPEN;
        }
        self.data.forward();
        for _ in 0..SETTLE_STEPS {
            self.apply(&NOOP);
        }
        self.step = 0;
    }

    /// Executes one 20 Hz control step of LIBERO's 7-D action: the position target moves by
    /// `a[0..3] * 0.05 m`, the orientation by the axis-angle `a[3..6] * 0.5 rad`, the gripper opens
    /// at -1 and closes at +1. Values outside [-1, 1] are clipped, NaN reads as 0.
    pub fn apply(&mut self, action: &[f32; ACTION_DIM]) {
        let a: Vec<f64> =
            action.iter().map(|&v| if v.is_finite() { (v as f64).clamp(-1.0, 1.0) } else { 0.0 }).collect();
        let start = self.target_pos;
        for k in 0..3 {
            self.target_pos[k] = (self.target_pos[k] + a[k] * POS_SCALE).clamp(WORKSPACE[k].0, WORKSPACE[k].1);
        }
        let start_quat = self.target_quat;
        let delta = quat_from_axis_angle([a[3] * ROT_SCALE, a[4] * ROT_SCALE, a[5] * ROT_SCALE]);
        self.target_quat = normalize(quat_mul(delta, self.target_quat));
        self.gripper_ctrl = (1.0 - a[6]) / 2.0 * FINGER_OPEN;
        self.data.ctrl_mut()[0] = self.gripper_ctrl;
        self.data.ctrl_mut()[1] = self.gripper_ctrl;
        // The mocap moves along the segment over the control step, as a pose controller would
        // track its target, instead of jumping 5 cm at once.
        for s in 1..=SUBSTEPS {
            let f = s as f64 / SUBSTEPS as f64;
            let mut p = [0.0; 3];
            for k in 0..3 {
                p[k] = start[k] + (self.target_pos[k] - start[k]) * f;
            }
            self.data.mocap_pos_mut()[0] = p;
            self.data.mocap_quat_mut()[0] = normalize(nlerp(start_quat, self.target_quat, f));
            self.data.step();
        }
        self.step += 1;
    }

    /// Control steps taken since the settle steps.
    pub fn step_count(&self) -> u32 {
        self.step
    }

    /// World position and orientation of scene item `i` (task object order).
    pub fn item_pose(&self, i: usize) -> ([f64; 3], [f64; 4]) {
        let adr = self.items[i].qpos_adr;
        let q = &self.data.qpos()[adr..adr + 7];
        ([q[0], q[1], q[2]], [q[3], q[4], q[5], q[6]])
    }

    /// Index (task object order) of the item with instance name `instance`.
    pub fn item_index(&self, instance: &str) -> Option<usize> {
        self.task.objects.iter().position(|o| o.instance == instance)
    }

    /// The scene's fixtures.
    pub fn fixtures(&self) -> &[scene::Fixture] {
        &self.fixtures
    }

    /// Position of a fixture joint by name.
    pub fn joint_qpos(&self, name: &str) -> Option<f64> {
        self.fixture_joints.iter().find(|(n, _)| n == name).map(|(_, adr)| self.data.qpos()[*adr])
    }

    /// Places item `i` at a pose and fixture joints at positions, with zero velocity, and
    /// recomputes positions and contacts (for constructed states in tests and tools).
    pub fn set_state(&mut self, items: &[(usize, [f64; 3], [f64; 4])], joints: &[(&str, f64)]) {
        for &(i, p, q) in items {
            let adr = self.items[i].qpos_adr;
            self.data.qpos_mut()[adr..adr + 7].copy_from_slice(&[p[0], p[1], p[2], q[0], q[1], q[2], q[3]]);
        }
        for &(name, v) in joints {
            if let Some((_, adr)) = self.fixture_joints.iter().find(|(n, _)| n == name) {
                self.data.qpos_mut()[*adr] = v;
            }
        }
        self.data.qvel_mut().fill(0.0);
        self.data.forward();
    }

    /// Whether any geom of item `i` touches fixture `f` (its carcass or a moving part).
    pub fn item_touches_fixture(&self, i: usize, f: usize) -> bool {
        let bi = self.items[i].body;
        let Some(bodies) = self.fixture_bodies.get(f) else {
            return false;
        };
        self.data.contact().iter().any(|c| {
            let (b1, b2) =
                (self.geom_body.get(c.geom[0] as usize).copied(), self.geom_body.get(c.geom[1] as usize).copied());
            (b1 == Some(bi) && b2.is_some_and(|b| bodies.contains(&b)))
                || (b2 == Some(bi) && b1.is_some_and(|b| bodies.contains(&b)))
        })
    }

    /// Whether any geom of item `a` touches any geom of item `b`.
    pub fn items_touch(&self, a: usize, b: usize) -> bool {
        let (ba, bb) = (self.items[a].body, self.items[b].body);
        self.data.contact().iter().any(|c| {
            let (g1, g2) = (c.geom[0] as usize, c.geom[1] as usize);
            let (b1, b2) = (self.geom_body.get(g1).copied(), self.geom_body.get(g2).copied());
            (b1 == Some(ba) && b2 == Some(bb)) || (b1 == Some(bb) && b2 == Some(ba))
        })
    }

    /// Whether the task's goal conjunction holds now.
    pub fn goal_reached(&self) -> bool {
        predicate::goal_holds(self)
    }

    /// The observation at the current step.
    pub fn observation(&self, episode_id: u64, max_steps: u32) -> Observation {
        let mut o = crate::world::observation_of(&self.task, episode_id, self.step, max_steps);
        let hand = self.data.xpos()[self.hand_body];
        o.eef_pos = [hand[0] as f32, hand[1] as f32, hand[2] as f32];
        let aa = axis_angle_from_quat(self.data.xquat()[self.hand_body]);
        o.eef_axis_angle = [aa[0] as f32, aa[1] as f32, aa[2] as f32];
        o.gripper = [self.data.qpos()[self.finger_qpos[0]] as f32, self.data.qpos()[self.finger_qpos[1]] as f32];
        for (slot, (_, adr)) in o.fixture_qpos.iter_mut().zip(&self.fixture_joints) {
            *slot = self.data.qpos()[*adr] as f32;
        }
        let n = self.task.objects.len().min(MAX_ENTITIES);
        for i in 0..n {
            let (p, q) = self.item_pose(i);
            o.entities[i] = EntityPose {
                entity: self.task.objects[i].entity,
                instance: self.task.objects[i].instance_index,
                pos: [p[0] as f32, p[1] as f32, p[2] as f32],
                quat: [q[0] as f32, q[1] as f32, q[2] as f32, q[3] as f32],
            };
        }
        // Fixtures follow the objects: their pose, for the annotator's words about them.
        let mut used = n;
        for f in self.fixtures.iter() {
            if used == MAX_ENTITIES {
                break;
            }
            let instance =
                f.instance.rsplit('_').next().and_then(|k| k.parse::<u32>().ok()).map_or(0, |k| k.saturating_sub(1));
            o.entities[used] = EntityPose {
                entity: f.entity,
                instance,
                pos: [f.pos[0] as f32, f.pos[1] as f32, 0.0],
                quat: [1.0, 0.0, 0.0, 0.0],
            };
            used += 1;
        }
        o.n_entities = used as u32;
        o
    }
}

/// Normalised linear interpolation between two quaternions along the short arc.
fn nlerp(a: [f64; 4], b: [f64; 4], f: f64) -> [f64; 4] {
    let dot: f64 = a.iter().zip(b.iter()).map(|(x, y)| x * y).sum();
    let s = if dot < 0.0 { -1.0 } else { 1.0 };
    [0, 1, 2, 3].map(|k| a[k] * (1.0 - f) + s * b[k] * f)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::suite::{task, Suite};
    use crate::{episode, expert, layout};

    fn run(env: &mut Env, seed: u64, episode_index: u32) -> (episode::EpisodeOutcome, Vec<f64>) {
        env.reset(layout::init_index_for(seed, episode_index));
        let out =
            episode::run_episode(env, 7, 300, |_, o| Some(episode::chunk_for(o, expert::expert_chunk(o)))).unwrap();
        (out, env.data.qpos().to_vec())
    }

    #[test]
    fn a_seeded_episode_replays_exactly() {
        let t = task(Suite::Goal, 7).unwrap();
        let mut a = Env::new(t).unwrap();
        let mut b = Env::new(t).unwrap();
        let first = run(&mut a, 42, 3);
        // The same world reused after another episode, and a fresh world, give the same outcome,
        // step count and final state, bit for bit.
        let _ = run(&mut a, 123, 0);
        let again = run(&mut a, 42, 3);
        let fresh = run(&mut b, 42, 3);
        assert!(first.0.success);
        assert_eq!(first, again);
        assert_eq!(first, fresh);
    }

    #[test]
    fn fingers_pressed_past_each_other_open_again() {
        // A closed gripper knocked against a drawer handle was seen with its fingers pressed
        // 12 mm each past closed, their pads overlapping; while the pads collided, that contact
        // held them there and no open command could part them.
        let mut env = Env::new(task(Suite::Goal, 0).unwrap()).unwrap();
        env.reset(0);
        let close = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let open = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
        env.apply(&close);
        for &adr in &env.finger_qpos.clone() {
            env.data.qpos_mut()[adr] = -0.012;
        }
        env.data.qvel_mut().fill(0.0);
        env.data.forward();
        for _ in 0..10 {
            env.apply(&open);
        }
        let g = env.observation(0, 300).gripper;
        assert!(f64::from(g[0] + g[1]) > 2.0 * FINGER_OPEN - 0.01, "the fingers stay at {g:?}");
    }

    #[test]
    fn a_broken_scene_is_refused_with_mujocos_message_and_the_file_name() {
        let t = task(Suite::Object, 0).unwrap();
        let err =
            Env::from_mjcf(t, "<mujoco><worldbody><geom type=\"box\"", "broken_scene.xml").err().unwrap().to_string();
        assert!(err.contains("broken_scene.xml") && err.contains("MuJoCo refused"), "{err}");
        assert!(err.to_lowercase().contains("xml") || err.contains("Error"), "MuJoCo's own text: {err}");
        let err = Env::from_mjcf(
            t,
            "<mujoco><worldbody><geom type=\"sphere\" size=\"0.1\"/></worldbody></mujoco>",
            "empty.xml",
        )
        .err()
        .unwrap()
        .to_string();
        assert!(err.contains("empty.xml") && err.contains("alphabet_soup_1"), "{err}");
        let err = Env::from_file(t, std::path::Path::new("/no/such/scene.xml")).err().unwrap().to_string();
        assert!(err.contains("/no/such/scene.xml"), "{err}");
    }
}
