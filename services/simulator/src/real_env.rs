//! The real LIBERO world: a task's exported robosuite scene in MuJoCo, reset from LIBERO's init
//! states, driven by robosuite's OSC_POSE controller and Panda gripper ([`crate::osc`]), its goal
//! checked as LIBERO's `check_success` does ([`cotbus_libero::real`]).
//!
//! One control step is robosuite's: 25 substeps of 2 ms; at each, the kinematics are brought up to
//! date (`mj_forward`), the controller computes the arm torques from them (the goal set at the first
//! substep), the gripper command moves one notch, and `mj_step` advances. LIBERO evaluates the goal
//! after the last substep on the kinematics that step computed, and so does [`RealEnv::goal_reached`].

use crate::osc::{ArmState, Osc, ARM};
use cotbus_libero::action::{NOOP, SETTLE_STEPS};
use cotbus_libero::real::{self, ExportError, GoalStateView, NameKind, RealTask, ResolvedCheck};
use cotbus_libero::rotation::axis_angle_robosuite;
use cotbus_libero::suite::{SceneItem, Task};
use ipc_schema::entity::EntityId;
use ipc_schema::messages::{EntityPose, Observation, ACTION_DIM, MAX_ENTITIES, MAX_FIXTURE_JOINTS};
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::MjtJoint;
use mujoco_rs::wrappers::mj_model::MjtObjBase as MjtObj;
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Errors of opening a real LIBERO task.
#[derive(Debug, thiserror::Error)]
pub enum RealEnvError {
    /// The export is missing, unreadable or inconsistent.
    #[error(transparent)]
    Export(#[from] ExportError),
    /// MuJoCo did not compile the scene (a moved asset, an edited file).
    #[error("MuJoCo refused the scene {path}: {message}")]
    Model { path: PathBuf, message: String },
    /// The scene lacks something the export names.
    #[error("scene {path}: {message}")]
    Missing { path: PathBuf, message: String },
}

/// One real LIBERO task's world at one fixture seed.
pub struct RealEnv {
    task: Task,
    real: RealTask,
    scene: PathBuf,
    model: Arc<MjModel>,
    data: MjData<Arc<MjModel>>,
    arm_qpos: [usize; ARM],
    arm_dof: [usize; ARM],
    arm_actuators: [usize; ARM],
    gripper_actuators: [usize; 2],
    gripper_ranges: [[f64; 2]; 2],
    gripper_qpos: [usize; 2],
    /// The bodies the two finger joints move (left, right).
    finger_bodies: [usize; 2],
    eef_site: usize,
    eef_body: usize,
    /// The task's objects, in task order: (entity, instance index, body).
    objects: Vec<(EntityId, u32, usize)>,
    /// The fixtures: (entity, instance index, body).
    fixtures: Vec<(EntityId, u32, usize)>,
    /// The fixtures' hinge and slide joints' qpos addresses, in `Observation::fixture_qpos` order.
    fixture_joints: Vec<usize>,
    goal: Vec<ResolvedCheck>,
    osc: Osc,
    /// The controller's reading at reset, used at the episode's first substep (robosuite reads
    /// the robot afresh only after its first torque computation).
    reset_reading: ArmState,
    first_substep: bool,
    substeps: usize,
    step: u32,
    full_m: Vec<f64>,
    /// Scratch state for [`RealEnv::goal_on_state`], made on first use.
    probe: Option<MjData<Arc<MjModel>>>,
}

impl RealEnv {
    /// Opens task `task` of the export in `dir` with the scene of fixture seed `seed`.
    pub fn open(dir: &Path, task: &Task, seed: u64) -> Result<Self, RealEnvError> {
        let real = RealTask::load(dir, task)?;
        let scene = real.scene_path(seed)?;
        let model = MjModel::from_xml(&scene)
            .map_err(|e| RealEnvError::Model { path: scene.clone(), message: e.to_string() })?;
        let missing = |message: String| RealEnvError::Missing { path: scene.clone(), message };
        let m = model.ffi();
        if m.nq as usize != real.nq || m.nv as usize != real.nv {
            return Err(missing(format!(
                "nq {} nv {}, the init states are for nq {} nv {}",
                m.nq, m.nv, real.nq, real.nv
            )));
        }
        let r = &real.robot;
        if r.arm_joints.len() != ARM {
            return Err(missing(format!("{} arm joints, the controller drives {ARM}", r.arm_joints.len())));
        }
        let id = |kind: MjtObj, name: &str| model.name_to_id(kind, name);
        let need =
            |kind: MjtObj, name: &str| id(kind, name).ok_or_else(|| missing(format!("no {kind:?} named {name}")));
        let mut arm_qpos = [0; ARM];
        let mut arm_dof = [0; ARM];
        let mut arm_actuators = [0; ARM];
        for k in 0..ARM {
            let j = need(MjtObj::mjOBJ_JOINT, &r.arm_joints[k])?;
            arm_qpos[k] = model.jnt_qposadr()[j] as usize;
            arm_dof[k] = model.jnt_dofadr()[j] as usize;
            arm_actuators[k] = need(MjtObj::mjOBJ_ACTUATOR, &r.arm_actuators[k])?;
        }
        let mut gripper_actuators = [0; 2];
        let mut gripper_ranges = [[0.0; 2]; 2];
        let mut gripper_qpos = [0; 2];
        let mut finger_bodies = [0; 2];
        for k in 0..2 {
            gripper_actuators[k] = need(MjtObj::mjOBJ_ACTUATOR, &r.gripper_actuators[k])?;
            gripper_ranges[k] = model.actuator_ctrlrange()[gripper_actuators[k]];
            let j = need(MjtObj::mjOBJ_JOINT, r.gripper_joints.get(k).map_or("", String::as_str))?;
            gripper_qpos[k] = model.jnt_qposadr()[j] as usize;
            finger_bodies[k] = model.jnt_bodyid()[j] as usize;
        }
        let eef_site = need(MjtObj::mjOBJ_SITE, &r.eef_site)?;
        let eef_body = need(MjtObj::mjOBJ_BODY, &r.eef_body)?;
        // robosuite names an object's root body `<instance>_main`.
        let item = |i: &SceneItem| {
            need(MjtObj::mjOBJ_BODY, &format!("{}_main", i.instance)).map(|b| (i.entity, i.instance_index, b))
        };
        let objects = task.objects.iter().map(item).collect::<Result<Vec<_>, _>>()?;
        let fixtures = task.fixtures.iter().map(item).collect::<Result<Vec<_>, _>>()?;
        let mut fixture_joints = Vec::new();
        for f in &task.fixtures {
            let prefix = format!("{}_", f.instance);
            for j in 0..model.ffi().njnt as usize {
                let slide_or_hinge = matches!(model.jnt_type()[j], MjtJoint::mjJNT_SLIDE | MjtJoint::mjJNT_HINGE);
                let named = model.id_to_name(MjtObj::mjOBJ_JOINT, j).is_some_and(|n| n.starts_with(&prefix));
                if slide_or_hinge && named {
                    fixture_joints.push(model.jnt_qposadr()[j] as usize);
                }
            }
        }
        if fixture_joints.len() > MAX_FIXTURE_JOINTS {
            return Err(missing(format!(
                "{} fixture joints, the observation holds {MAX_FIXTURE_JOINTS}",
                fixture_joints.len()
            )));
        }
        let goal = real::resolve_goal(&real.goal, |kind, name| {
            let obj = match kind {
                NameKind::Body => MjtObj::mjOBJ_BODY,
                NameKind::Geom => MjtObj::mjOBJ_GEOM,
                NameKind::Site => MjtObj::mjOBJ_SITE,
                NameKind::Joint => MjtObj::mjOBJ_JOINT,
            };
            let i = id(obj, name)?;
            // A joint check reads the joint's first qpos.
            Some(if kind == NameKind::Joint { model.jnt_qposadr()[i] as usize } else { i })
        })
        .map_err(missing)?;
        let osc = Osc::new(r);
        let reset_reading = ArmState::from_reading(&real.scene(seed)?.reset_controller_state);
        let substeps = r.substeps();
        let nv = real.nv;
        let model = Arc::new(model);
        Ok(Self {
            task: task.clone(),
            scene,
            data: MjData::new(model.clone()),
            model,
            arm_qpos,
            arm_dof,
            arm_actuators,
            gripper_actuators,
            gripper_ranges,
            gripper_qpos,
            finger_bodies,
            eef_site,
            eef_body,
            objects,
            fixtures,
            fixture_joints,
            goal,
            osc,
            reset_reading,
            first_substep: true,
            substeps,
            step: 0,
            full_m: vec![0.0; nv * nv],
            probe: None,
            real,
        })
    }

    /// The project's task this world runs.
    pub fn task(&self) -> &Task {
        &self.task
    }

    /// The export's record of the task (instruction, goal, init states, constants).
    pub fn real_task(&self) -> &RealTask {
        &self.real
    }

    /// The MuJoCo state, for the renderer.
    pub fn data_mut(&mut self) -> &mut MjData<Arc<MjModel>> {
        &mut self.data
    }

    /// Resets to LIBERO's init state `index` (time, qpos, qvel), as `env.set_init_state` does,
    /// with the controller as a reset leaves it, then runs the settle steps of the no-op action.
    pub fn reset(&mut self, index: usize) -> Result<(), RealEnvError> {
        self.reset_without_settling(index)?;
        for _ in 0..SETTLE_STEPS {
            self.apply_f64(&NOOP.map(f64::from));
        }
        self.step = 0;
        Ok(())
    }

    /// [`RealEnv::reset`] without the settle steps (the parity check replays them as actions).
    pub fn reset_without_settling(&mut self, index: usize) -> Result<(), RealEnvError> {
        let (time, qpos, qvel) = self.real.init_state(index)?;
        let (qpos, qvel) = (qpos.to_vec(), qvel.to_vec());
        self.reset_to_state(time, &qpos, &qvel)
    }

    /// Resets to a given state (time, qpos, qvel), as `env.set_init_state` would, without the
    /// settle steps; the lengths must be the model's.
    pub fn reset_to_state(&mut self, time: f64, qpos: &[f64], qvel: &[f64]) -> Result<(), RealEnvError> {
        if qpos.len() != self.real.nq || qvel.len() != self.real.nv {
            return Err(RealEnvError::Missing {
                path: self.scene.clone(),
                message: format!(
                    "a state of {} qpos and {} qvel, the model has {} and {}",
                    qpos.len(),
                    qvel.len(),
                    self.real.nq,
                    self.real.nv
                ),
            });
        }
        self.data.reset();
        // SAFETY: `time` is a plain field of the data this struct owns.
        unsafe { self.data.ffi_mut().time = time };
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        self.osc.reset();
        self.first_substep = true;
        self.step = 0;
        Ok(())
    }

    /// One 20 Hz control step of a LIBERO action (see [`crate::osc`]); NaN reads as 0.
    pub fn apply(&mut self, action: &[f32; ACTION_DIM]) {
        self.apply_f64(&action.map(|v| if v.is_finite() { f64::from(v) } else { 0.0 }));
    }

    /// [`RealEnv::apply`] in double precision.
    pub fn apply_f64(&mut self, action: &[f64; ACTION_DIM]) {
        let arm_action = [action[0], action[1], action[2], action[3], action[4], action[5]];
        for substep in 0..self.substeps {
            self.data.forward();
            let mut state = self.arm_state();
            if std::mem::take(&mut self.first_substep) {
                state = ArmState { bias: state.bias, ..self.reset_reading.clone() };
            }
            if substep == 0 {
                self.osc.set_goal(&arm_action, &state);
            }
            let torques = self.osc.torques(&state);
            let gripper = self.osc.gripper_step(action[6]);
            let ctrl = self.data.ctrl_mut();
            for k in 0..ARM {
                ctrl[self.arm_actuators[k]] = torques[k];
            }
            for k in 0..2 {
                let [lo, hi] = self.gripper_ranges[k];
                ctrl[self.gripper_actuators[k]] = 0.5 * (hi + lo) + 0.5 * (hi - lo) * gripper[k];
            }
            self.data.step();
        }
        self.step += 1;
    }

    fn arm_state(&mut self) -> ArmState {
        let nv = self.real.nv;
        let (jacp, jacr) = self.data.jac_site(true, true, self.eef_site);
        let qvel = self.data.qvel();
        let dot = |row: &[f64]| row.iter().zip(qvel).map(|(a, b)| a * b).sum::<f64>();
        let ee_vel = Vector3::from_fn(|r, _| dot(&jacp[r * nv..(r + 1) * nv]));
        let ee_angvel = Vector3::from_fn(|r, _| dot(&jacr[r * nv..(r + 1) * nv]));
        let jac = SMatrix::<f64, 6, ARM>::from_fn(|r, c| {
            let d = self.arm_dof[c];
            if r < 3 {
                jacp[r * nv + d]
            } else {
                jacr[(r - 3) * nv + d]
            }
        });
        let _ = self.data.full_m(&mut self.full_m);
        let mass = SMatrix::<f64, ARM, ARM>::from_fn(|r, c| self.full_m[self.arm_dof[r] * nv + self.arm_dof[c]]);
        let bias = SVector::<f64, ARM>::from_fn(|k, _| self.data.qfrc_bias()[self.arm_dof[k]]);
        let q = SVector::<f64, ARM>::from_fn(|k, _| self.data.qpos()[self.arm_qpos[k]]);
        let qdot = SVector::<f64, ARM>::from_fn(|k, _| self.data.qvel()[self.arm_dof[k]]);
        let p = self.data.site_xpos()[self.eef_site];
        let ee_ori = Matrix3::from_row_slice(&self.data.site_xmat()[self.eef_site]);
        ArmState { ee_pos: Vector3::new(p[0], p[1], p[2]), ee_ori, ee_vel, ee_angvel, jac, mass, bias, q, qdot }
    }

    /// Control steps taken since the settle steps.
    pub fn step_count(&self) -> u32 {
        self.step
    }

    /// LIBERO's `check_success` now.
    pub fn goal_reached(&self) -> bool {
        real::goal_holds(&self.goal, &View(&self.data))
    }

    /// LIBERO's `check_success` on another state (qpos, qvel) of this scene, its kinematics and
    /// contacts computed afresh in a scratch copy; this world's own state is left as it is.
    pub fn goal_on_state(&mut self, qpos: &[f64], qvel: &[f64]) -> bool {
        let model = &self.model;
        let probe = self.probe.get_or_insert_with(|| MjData::new(model.clone()));
        probe.qpos_mut().copy_from_slice(qpos);
        probe.qvel_mut().copy_from_slice(qvel);
        probe.forward();
        real::goal_holds(&self.goal, &View(probe))
    }

    /// The generalized positions.
    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    /// The generalized velocities.
    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// The grip site's position (robosuite's `robot0_eef_pos`).
    pub fn eef_pos(&self) -> [f64; 3] {
        self.data.site_xpos()[self.eef_site]
    }

    /// The two finger joints' positions (robosuite's `robot0_gripper_qpos`).
    pub fn gripper_qpos(&self) -> [f64; 2] {
        self.gripper_qpos.map(|a| self.data.qpos()[a])
    }

    /// The observation in LIBERO's conventions: `eef_pos` is robosuite's `robot0_eef_pos` (the
    /// grip site), `eef_axis_angle` its `quat2axisangle(robot0_eef_quat)` (the hand body), `gripper`
    /// its `robot0_gripper_qpos`; the entity poses are the objects' and then the fixtures' root
    /// bodies (privileged state, for the oracle and the state-reading actors).
    pub fn observation(&self, episode_id: u64, max_steps: u32) -> Observation {
        let mut o = crate::world::observation_of(&self.task, episode_id, self.step, max_steps);
        o.eef_pos = self.eef_pos().map(|v| v as f32);
        o.eef_axis_angle = axis_angle_robosuite(self.data.xquat()[self.eef_body]).map(|v| v as f32);
        o.gripper = self.gripper_qpos().map(|v| v as f32);
        for (slot, &adr) in o.fixture_qpos.iter_mut().zip(&self.fixture_joints) {
            *slot = self.data.qpos()[adr] as f32;
        }
        let items = self.objects.iter().chain(&self.fixtures).take(MAX_ENTITIES);
        let mut n = 0;
        for (slot, &(entity, instance, body)) in o.entities.iter_mut().zip(items) {
            let (p, q) = (self.data.xpos()[body], self.data.xquat()[body]);
            *slot = EntityPose { entity, instance, pos: p.map(|v| v as f32), quat: q.map(|v| v as f32) };
            n += 1;
        }
        o.n_entities = n;
        o
    }

    /// The goal's checks, with the ids they read (privileged: for the expert).
    pub fn goal_checks(&self) -> &[ResolvedCheck] {
        &self.goal
    }

    /// A site's world position.
    pub fn site_pos(&self, site: usize) -> [f64; 3] {
        self.data.site_xpos()[site]
    }

    /// The world-frame corners of the boxes of a body's collision geoms (those that collide:
    /// contype or conaffinity set), each geom's own box in its frame.
    fn collision_corners(&self, body: usize) -> Vec<[f64; 3]> {
        let m = self.data.model();
        let mut corners = Vec::new();
        for g in 0..m.ffi().ngeom as usize {
            if m.geom_bodyid()[g] as usize != body || (m.geom_contype()[g] == 0 && m.geom_conaffinity()[g] == 0) {
                continue;
            }
            let [cx, cy, cz, hx, hy, hz] = m.geom_aabb()[g];
            let (p, r) = (self.data.geom_xpos()[g], self.data.geom_xmat()[g]);
            for corner in 0..8 {
                let local = [
                    cx + if corner & 1 == 0 { -hx } else { hx },
                    cy + if corner & 2 == 0 { -hy } else { hy },
                    cz + if corner & 4 == 0 { -hz } else { hz },
                ];
                corners.push(std::array::from_fn(|k| {
                    p[k] + r[3 * k] * local[0] + r[3 * k + 1] * local[1] + r[3 * k + 2] * local[2]
                }));
            }
        }
        corners
    }

    /// The world-frame bounding box (min, max corners) of a body's collision geoms; the body's
    /// position when it has none.
    pub fn body_box(&self, body: usize) -> ([f64; 3], [f64; 3]) {
        let corners = self.collision_corners(body);
        if corners.is_empty() {
            let p = self.data.xpos()[body];
            return (p, p);
        }
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for w in corners {
            for k in 0..3 {
                lo[k] = lo[k].min(w[k]);
                hi[k] = hi[k].max(w[k]);
            }
        }
        (lo, hi)
    }

    /// The direction (world xy, unit) along which the fingers close: from the left finger's body
    /// to the right one's.
    pub fn finger_axis(&self) -> [f64; 2] {
        let (l, r) = (self.data.xpos()[self.finger_bodies[0]], self.data.xpos()[self.finger_bodies[1]]);
        let (dx, dy) = (r[0] - l[0], r[1] - l[1]);
        let n = (dx * dx + dy * dy).sqrt().max(1e-9);
        [dx / n, dy / n]
    }

    /// A body's half extents along its own x and y axes (its collision geoms' boxes), and those
    /// axes in world xy: what a grasp lines the fingers up with.
    pub fn body_footprint(&self, body: usize) -> ([f64; 2], [[f64; 2]; 2]) {
        let (bp, br) = (self.data.xpos()[body], self.data.xmat()[body]);
        let mut half = [0.0f64; 2];
        for c in self.collision_corners(body) {
            let w = [c[0] - bp[0], c[1] - bp[1], c[2] - bp[2]];
            for (a, h) in half.iter_mut().enumerate() {
                // The body's axis a is column a of its orientation.
                *h = h.max((br[a] * w[0] + br[3 + a] * w[1] + br[6 + a] * w[2]).abs());
            }
        }
        (half, [[br[0], br[3]], [br[1], br[4]]])
    }

    /// The arm's joint positions (robosuite's `robot0_joint_pos`).
    pub fn arm_qpos(&self) -> [f64; ARM] {
        self.arm_qpos.map(|a| self.data.qpos()[a])
    }
}

/// How far one state is from another, joint by joint.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct StateDifference {
    /// Largest arm joint difference (rad).
    pub arm: f64,
    /// Largest position difference of a free body (m).
    pub body_position: f64,
    /// Largest rotation between the two orientations of a free body (rad; q and -q are one).
    pub body_rotation: f64,
    /// Largest difference of any other hinge or slide joint (fingers, drawers, doors, knobs).
    pub joints: f64,
}

impl StateDifference {
    /// The larger of each field.
    pub fn max(self, o: Self) -> Self {
        Self {
            arm: self.arm.max(o.arm),
            body_position: self.body_position.max(o.body_position),
            body_rotation: self.body_rotation.max(o.body_rotation),
            joints: self.joints.max(o.joints),
        }
    }
}

impl RealEnv {
    /// This world's qpos against another's (`other` laid out as this model's qpos).
    pub fn state_difference(&self, other: &[f64]) -> StateDifference {
        use mujoco_rs::wrappers::mj_model::MjtJoint;
        let model = self.data.model();
        let q = self.data.qpos();
        let mut d = StateDifference::default();
        for (j, t) in model.jnt_type().iter().enumerate() {
            let a = model.jnt_qposadr()[j] as usize;
            match *t {
                MjtJoint::mjJNT_FREE => {
                    let p = (0..3).map(|k| (q[a + k] - other[a + k]).powi(2)).sum::<f64>().sqrt();
                    let dot: f64 = (3..7).map(|k| q[a + k] * other[a + k]).sum();
                    d.body_position = d.body_position.max(p);
                    d.body_rotation = d.body_rotation.max(2.0 * dot.abs().min(1.0).acos());
                }
                MjtJoint::mjJNT_BALL => {
                    let dot: f64 = (0..4).map(|k| q[a + k] * other[a + k]).sum();
                    d.joints = d.joints.max(2.0 * dot.abs().min(1.0).acos());
                }
                _ if self.arm_qpos.contains(&a) => d.arm = d.arm.max((q[a] - other[a]).abs()),
                _ => d.joints = d.joints.max((q[a] - other[a]).abs()),
            }
        }
        d
    }
}

/// The goal checks' view of a MuJoCo state.
struct View<'a>(&'a MjData<Arc<MjModel>>);

impl GoalStateView for View<'_> {
    fn body_pos(&self, body: usize) -> [f64; 3] {
        self.0.xpos()[body]
    }
    fn site_pos(&self, site: usize) -> [f64; 3] {
        self.0.site_xpos()[site]
    }
    fn site_mat(&self, site: usize) -> [f64; 9] {
        self.0.site_xmat()[site]
    }
    fn joint_qpos(&self, qpos_adr: usize) -> f64 {
        self.0.qpos()[qpos_adr]
    }
    fn in_contact(&self, a: &[usize], b: &[usize]) -> bool {
        self.0.contact().iter().any(|c| {
            let (g1, g2) = (c.geom[0] as usize, c.geom[1] as usize);
            (a.contains(&g1) && b.contains(&g2)) || (a.contains(&g2) && b.contains(&g1))
        })
    }
}
