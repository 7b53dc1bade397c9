//! The real LIBERO benchmark as `scripts/libero/export.py` writes it from the installed packages:
//! per task the scene files (one per fixture-sampler seed), the 50 init states, the BDDL goal
//! resolved into the geometric checks LIBERO's `check_success` makes, and the robot's controller
//! constants. This module reads and checks that export and evaluates the goal over a
//! [`GoalStateView`]; the simulator implements the view for its MuJoCo world.

use crate::suite::{Suite, Task};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// The environment variable naming the folder scripts/setup-libero.sh fills (default: the
/// repository's `third_party/libero`): `venv/` with LIBERO and robosuite, `config/` (LIBERO's
/// config.yaml) and `export/` (what [`RealTask::load`] reads).
pub const HOME_ENV: &str = "COTBUS_LIBERO_HOME";
/// LIBERO's init-state layout: [time, qpos (nq), qvel (nv)].
pub const INIT_STATE_TIME: usize = 1;

/// Errors of reading the export.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The task's folder or file is not there.
    #[error("{path}: not found; export the real LIBERO with scripts/setup-libero.sh (it writes {what})")]
    Missing { path: PathBuf, what: &'static str },
    /// A file could not be read.
    #[error("{path}: {message}")]
    Read { path: PathBuf, message: String },
    /// task.json does not parse.
    #[error("{path}: not a task export: {message}")]
    Parse { path: PathBuf, message: String },
    /// The export disagrees with the project's task list or with itself.
    #[error("{path}: {message}")]
    Inconsistent { path: PathBuf, message: String },
    /// No scene was exported for this seed.
    #[error("{path}: no scene for fixture seed {seed} (exported: {exported}); re-export with --seeds")]
    NoScene { path: PathBuf, seed: u64, exported: String },
    /// An init state index past the 50 LIBERO ships.
    #[error("{path}: init state {index} asked, the task has {count}")]
    NoInitState { path: PathBuf, index: usize, count: usize },
}

/// One check of LIBERO's goal predicates (libero/envs/predicates and object_states), with the
/// names of the bodies, geoms, sites and joints it reads.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "check", rename_all = "snake_case")]
pub enum GoalCheck {
    /// `On(top, base)` for an object base: z(base) <= z(top), the two in contact, and their
    /// bodies' xy distance under 3 cm.
    OnObject { top: String, top_geoms: Vec<String>, base: String, base_geoms: Vec<String> },
    /// `On(body, region)`: the body's position, in the region site's frame, lies within the
    /// site's half extents in x and y and between its top and 10 cm above it; and, when the
    /// region belongs to a fixture, the body touches that fixture.
    OnSite { body: String, body_geoms: Vec<String>, site: String, size: [f64; 3], parent_geoms: Option<Vec<String>> },
    /// `In(body, region)`: the body's position inside the site's box, the box's half extents
    /// taken as |R size| (LIBERO's approximation), its floor lowered by 1 cm.
    InSite { body: String, site: String, size: [f64; 3] },
    /// `Open`, `Close`, `TurnOn`, `TurnOff`: joint positions against a threshold, for any or all
    /// of the joints.
    Joints { predicate: String, joints: Vec<String>, cmp: Comparison, value: f64, quantifier: Quantifier },
    /// A check LIBERO makes always true (a region without an `under` test).
    Always,
}

/// How a joint position is compared with its threshold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Comparison {
    Lt,
    Gt,
    Ge,
}

impl Comparison {
    fn holds(self, value: f64, threshold: f64) -> bool {
        match self {
            Comparison::Lt => value < threshold,
            Comparison::Gt => value > threshold,
            Comparison::Ge => value >= threshold,
        }
    }
}

/// Whether any or all joints must pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Quantifier {
    Any,
    All,
}

/// robosuite's OSC_POSE and Panda gripper constants for the task's robot, as the export read them
/// from the live controller.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct RobotConstants {
    pub arm_joints: Vec<String>,
    pub arm_actuators: Vec<String>,
    pub gripper_joints: Vec<String>,
    pub gripper_actuators: Vec<String>,
    /// The site the controller drives (the grip site); its position is `robot0_eef_pos`.
    pub eef_site: String,
    /// The body whose orientation is `robot0_eef_quat`.
    pub eef_body: String,
    pub kp: [f64; 6],
    pub kd: [f64; 6],
    pub input_max: [f64; 6],
    pub input_min: [f64; 6],
    pub output_max: [f64; 6],
    pub output_min: [f64; 6],
    /// The joint posture the nullspace term pulls toward (the robot's init_qpos).
    pub nullspace_posture: Vec<f64>,
    pub nullspace_kp: f64,
    pub torque_low: Vec<f64>,
    pub torque_high: Vec<f64>,
    /// How far the gripper command moves per substep (robosuite's PandaGripper.speed).
    pub gripper_speed: f64,
    pub control_freq: f64,
    pub model_timestep: f64,
    /// The controller's orientation goal when the episode starts (the end effector's orientation
    /// at the posture, row-major); kept until an action rotates.
    pub initial_goal_ori: [f64; 9],
}

impl RobotConstants {
    /// Physics substeps per control step (25 at 20 Hz and 2 ms).
    pub fn substeps(&self) -> usize {
        ((1.0 / self.control_freq) / self.model_timestep).round() as usize
    }
}

/// One exported scene: the file, how many reset edits it carries, and the controller's reading
/// at reset.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct SceneFile {
    pub file: String,
    pub edits: u32,
    pub reset_controller_state: ControllerReading,
}

/// What robosuite's OSC last read of the robot when the episode starts. It is built at reset
/// with the arm at its posture; `set_init_state` then moves the arm without telling it, and its
/// next read comes only after its first torque computation, so the first substep's goal and
/// torques use these values (all but the gravity compensation, which is read live).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ControllerReading {
    pub ee_pos: [f64; 3],
    /// Row-major.
    pub ee_ori: [f64; 9],
    pub ee_vel: [f64; 3],
    pub ee_angvel: [f64; 3],
    /// 6 x arm joints, row-major (translation rows first).
    pub jac: Vec<f64>,
    /// arm x arm, row-major.
    pub mass: Vec<f64>,
    pub q: Vec<f64>,
    pub qdot: Vec<f64>,
}

/// The cameras a LIBERO policy reads.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Cameras {
    pub agentview: String,
    pub eye_in_hand: String,
}

/// One task of the export (task.json).
#[derive(Debug, Clone, Deserialize)]
pub struct RealTask {
    pub suite: String,
    pub index: u32,
    pub name: String,
    /// What LIBERO's evaluation loops send the policy.
    pub instruction: String,
    /// The BDDL file's own language line.
    pub bddl_language: String,
    pub bddl_file: String,
    pub goal: Vec<GoalCheck>,
    pub robot: RobotConstants,
    pub cameras: Cameras,
    pub nq: usize,
    pub nv: usize,
    pub init_states: Vec<Vec<f64>>,
    pub scenes: std::collections::BTreeMap<String, SceneFile>,
    /// Where it was read from (set on load).
    #[serde(skip)]
    pub dir: PathBuf,
}

/// The folder scripts/setup-libero.sh fills: `$COTBUS_LIBERO_HOME`, else `third_party/libero`.
pub fn libero_home() -> PathBuf {
    std::env::var_os(HOME_ENV)
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../third_party/libero"))
}

/// The export folder, `export/` under [`libero_home`].
pub fn export_dir() -> PathBuf {
    libero_home().join("export")
}

impl RealTask {
    /// Reads task `task` from the export folder `dir` and checks it against the project's task
    /// list (same LIBERO name and instruction) and against itself (state sizes, scene files).
    pub fn load(dir: &Path, task: &Task) -> Result<Self, ExportError> {
        let folder = dir.join(task.suite.json_key()).join(task.index.to_string());
        let path = folder.join("task.json");
        if !path.exists() {
            return Err(ExportError::Missing { path, what: "one folder per task with task.json and its scenes" });
        }
        let text = std::fs::read_to_string(&path)
            .map_err(|e| ExportError::Read { path: path.clone(), message: e.to_string() })?;
        let mut real: RealTask = serde_json::from_str(&text)
            .map_err(|e| ExportError::Parse { path: path.clone(), message: e.to_string() })?;
        real.dir = folder;
        let bad = |message: String| ExportError::Inconsistent { path: path.clone(), message };
        if Suite::parse(&real.suite) != Some(task.suite) || real.index != task.index {
            return Err(bad(format!(
                "holds {} task {}, expected {} task {}",
                real.suite,
                real.index,
                task.suite.json_key(),
                task.index
            )));
        }
        if real.name != task.name || real.instruction != task.instruction {
            return Err(bad(format!(
                "LIBERO's task is \"{}\" (\"{}\"), the project's list says \"{}\" (\"{}\")",
                real.name, real.instruction, task.name, task.instruction
            )));
        }
        let width = INIT_STATE_TIME + real.nq + real.nv;
        if let Some((i, s)) = real.init_states.iter().enumerate().find(|(_, s)| s.len() != width) {
            return Err(bad(format!("init state {i} has {} values, expected {width}", s.len())));
        }
        let r = &real.robot;
        let arm = r.arm_joints.len();
        if arm == 0
            || r.arm_actuators.len() != arm
            || r.nullspace_posture.len() != arm
            || r.torque_low.len() != arm
            || r.torque_high.len() != arm
        {
            return Err(bad(format!("the robot's arm lists disagree ({arm} joints)")));
        }
        if r.gripper_actuators.len() != 2 || r.substeps() == 0 {
            return Err(bad("the robot needs a two-actuator gripper and at least one substep".into()));
        }
        for (seed, s) in &real.scenes {
            let c = &s.reset_controller_state;
            if c.jac.len() != 6 * arm || c.mass.len() != arm * arm || c.q.len() != arm || c.qdot.len() != arm {
                return Err(bad(format!("scene of seed {seed}: the controller reading is not for {arm} joints")));
            }
        }
        Ok(real)
    }

    /// The scene of fixture seed `seed`.
    pub fn scene(&self, seed: u64) -> Result<&SceneFile, ExportError> {
        self.scenes.get(&seed.to_string()).ok_or_else(|| ExportError::NoScene {
            path: self.dir.clone(),
            seed,
            exported: self.scenes.keys().cloned().collect::<Vec<_>>().join(", "),
        })
    }

    /// The scene file for fixture seed `seed`.
    pub fn scene_path(&self, seed: u64) -> Result<PathBuf, ExportError> {
        Ok(self.dir.join(&self.scene(seed)?.file))
    }

    /// Init state `index` as (time, qpos, qvel).
    pub fn init_state(&self, index: usize) -> Result<(f64, &[f64], &[f64]), ExportError> {
        let s = self.init_states.get(index).ok_or_else(|| ExportError::NoInitState {
            path: self.dir.clone(),
            index,
            count: self.init_states.len(),
        })?;
        Ok((s[0], &s[1..1 + self.nq], &s[1 + self.nq..]))
    }
}

/// What the goal checks read of a world state, by the ids [`resolve_goal`] looked up.
pub trait GoalStateView {
    /// A body's world position.
    fn body_pos(&self, body: usize) -> [f64; 3];
    /// A site's world position.
    fn site_pos(&self, site: usize) -> [f64; 3];
    /// A site's orientation, row-major.
    fn site_mat(&self, site: usize) -> [f64; 9];
    /// A joint's position (its first qpos).
    fn joint_qpos(&self, joint: usize) -> f64;
    /// Whether any geom of `a` touches any geom of `b` in the current contacts.
    fn in_contact(&self, a: &[usize], b: &[usize]) -> bool;
}

/// The kinds of names a goal check refers to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NameKind {
    Body,
    Geom,
    Site,
    Joint,
}

/// A goal check with its names looked up.
#[derive(Debug, Clone, PartialEq)]
pub enum ResolvedCheck {
    OnObject { top: usize, top_geoms: Vec<usize>, base: usize, base_geoms: Vec<usize> },
    OnSite { body: usize, body_geoms: Vec<usize>, site: usize, size: [f64; 3], parent_geoms: Option<Vec<usize>> },
    InSite { body: usize, site: usize, size: [f64; 3] },
    Joints { joints: Vec<usize>, cmp: Comparison, value: f64, quantifier: Quantifier },
    Always,
}

/// Looks up every name the checks use; the first unknown name is the error.
pub fn resolve_goal(
    checks: &[GoalCheck],
    id: impl Fn(NameKind, &str) -> Option<usize>,
) -> Result<Vec<ResolvedCheck>, String> {
    let one = |kind: NameKind, name: &str| id(kind, name).ok_or_else(|| format!("the scene has no {kind:?} {name}"));
    let many = |kind: NameKind, names: &[String]| names.iter().map(|n| one(kind, n)).collect::<Result<Vec<_>, _>>();
    checks
        .iter()
        .map(|c| {
            Ok(match c {
                GoalCheck::OnObject { top, top_geoms, base, base_geoms } => ResolvedCheck::OnObject {
                    top: one(NameKind::Body, top)?,
                    top_geoms: many(NameKind::Geom, top_geoms)?,
                    base: one(NameKind::Body, base)?,
                    base_geoms: many(NameKind::Geom, base_geoms)?,
                },
                GoalCheck::OnSite { body, body_geoms, site, size, parent_geoms } => ResolvedCheck::OnSite {
                    body: one(NameKind::Body, body)?,
                    body_geoms: many(NameKind::Geom, body_geoms)?,
                    site: one(NameKind::Site, site)?,
                    size: *size,
                    parent_geoms: parent_geoms.as_deref().map(|g| many(NameKind::Geom, g)).transpose()?,
                },
                GoalCheck::InSite { body, site, size } => ResolvedCheck::InSite {
                    body: one(NameKind::Body, body)?,
                    site: one(NameKind::Site, site)?,
                    size: *size,
                },
                GoalCheck::Joints { joints, cmp, value, quantifier, .. } => ResolvedCheck::Joints {
                    joints: many(NameKind::Joint, joints)?,
                    cmp: *cmp,
                    value: *value,
                    quantifier: *quantifier,
                },
                GoalCheck::Always => ResolvedCheck::Always,
            })
        })
        .collect()
}

fn mat_vec(m: &[f64; 9], v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|r| m[3 * r] * v[0] + m[3 * r + 1] * v[1] + m[3 * r + 2] * v[2])
}

impl ResolvedCheck {
    /// Whether the check holds in `state`, as LIBERO computes it.
    pub fn holds(&self, state: &impl GoalStateView) -> bool {
        match self {
            ResolvedCheck::OnObject { top, top_geoms, base, base_geoms } => {
                let (t, b) = (state.body_pos(*top), state.body_pos(*base));
                let xy = ((t[0] - b[0]).powi(2) + (t[1] - b[1]).powi(2)).sqrt();
                b[2] <= t[2] && state.in_contact(base_geoms, top_geoms) && xy < 0.03
            }
            ResolvedCheck::OnSite { body, body_geoms, site, size, parent_geoms } => {
                let (p, s, m) = (state.body_pos(*body), state.site_pos(*site), state.site_mat(*site));
                let d = mat_vec(&m, [p[0] - s[0], p[1] - s[1], p[2] - s[2]]);
                let under =
                    size[2] - 0.005 < d[2] && d[2] < size[2] + 0.10 && d[0].abs() < size[0] && d[1].abs() < size[1];
                under && parent_geoms.as_ref().is_none_or(|g| state.in_contact(g, body_geoms))
            }
            ResolvedCheck::InSite { body, site, size } => {
                let (p, s, m) = (state.body_pos(*body), state.site_pos(*site), state.site_mat(*site));
                let half = mat_vec(&m, *size).map(f64::abs);
                (0..3).all(|k| {
                    let lower = s[k] - half[k] - if k == 2 { 0.01 } else { 0.0 };
                    p[k] > lower && p[k] < s[k] + half[k]
                })
            }
            ResolvedCheck::Joints { joints, cmp, value, quantifier } => {
                let pass = |j: &usize| cmp.holds(state.joint_qpos(*j), *value);
                match quantifier {
                    Quantifier::Any => joints.iter().any(pass),
                    Quantifier::All => joints.iter().all(pass),
                }
            }
            ResolvedCheck::Always => true,
        }
    }
}

/// LIBERO's `check_success`: every check of the conjunction holds.
pub fn goal_holds(checks: &[ResolvedCheck], state: &impl GoalStateView) -> bool {
    checks.iter().all(|c| c.holds(state))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A world of one body at a position, one site, one joint and a contact flag.
    struct Toy {
        body: [f64; 3],
        site: [f64; 3],
        mat: [f64; 9],
        joint: f64,
        touching: bool,
    }

    impl GoalStateView for Toy {
        fn body_pos(&self, b: usize) -> [f64; 3] {
            if b == 0 {
                self.body
            } else {
                [self.body[0] + 0.01, self.body[1], self.body[2] - 0.05]
            }
        }
        fn site_pos(&self, _: usize) -> [f64; 3] {
            self.site
        }
        fn site_mat(&self, _: usize) -> [f64; 9] {
            self.mat
        }
        fn joint_qpos(&self, _: usize) -> f64 {
            self.joint
        }
        fn in_contact(&self, _: &[usize], _: &[usize]) -> bool {
            self.touching
        }
    }

    const EYE: [f64; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

    fn toy() -> Toy {
        Toy { body: [0.0, 0.0, 0.92], site: [0.0, 0.0, 0.9], mat: EYE, joint: 0.0, touching: true }
    }

    #[test]
    fn on_an_object_needs_contact_height_and_a_close_centre() {
        let c = ResolvedCheck::OnObject { top: 0, top_geoms: vec![0], base: 1, base_geoms: vec![1] };
        let mut w = toy();
        assert!(c.holds(&w));
        w.touching = false;
        assert!(!c.holds(&w), "no contact");
        w.touching = true;
        let below = ResolvedCheck::OnObject { top: 1, top_geoms: vec![1], base: 0, base_geoms: vec![0] };
        assert!(!below.holds(&w), "the base above the top");
    }

    #[test]
    fn in_a_region_uses_the_rotated_half_extents_and_a_lowered_floor() {
        let c = ResolvedCheck::InSite { body: 0, site: 0, size: [0.1, 0.02, 0.05] };
        let mut w = toy();
        w.body = [0.05, 0.0, 0.86];
        assert!(c.holds(&w), "inside, 4 cm below the centre, the floor at 0.84");
        w.body = [0.05, 0.0, 0.839];
        assert!(!c.holds(&w), "under the lowered floor");
        // Turned 90 degrees about z, the region's long side runs along y.
        w.mat = [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        w.body = [0.05, 0.0, 0.9];
        assert!(!c.holds(&w), "x is now the short side");
        w.body = [0.0, 0.05, 0.9];
        assert!(c.holds(&w));
    }

    #[test]
    fn on_a_region_is_a_slab_above_the_site_and_needs_the_fixture_contact() {
        let c = ResolvedCheck::OnSite {
            body: 0,
            body_geoms: vec![0],
            site: 0,
            size: [0.1, 0.1, 0.01],
            parent_geoms: Some(vec![2]),
        };
        let mut w = toy();
        w.body = [0.0, 0.0, 0.95];
        assert!(c.holds(&w));
        w.touching = false;
        assert!(!c.holds(&w));
        let free =
            ResolvedCheck::OnSite { body: 0, body_geoms: vec![0], site: 0, size: [0.1, 0.1, 0.01], parent_geoms: None };
        assert!(free.holds(&w), "a table region asks for no contact");
        w.body = [0.0, 0.0, 1.02];
        assert!(!free.holds(&w), "more than 10 cm above the region");
    }

    #[test]
    fn joint_thresholds_follow_the_quantifier() {
        let open = ResolvedCheck::Joints {
            joints: vec![0, 1],
            cmp: Comparison::Lt,
            value: -0.14,
            quantifier: Quantifier::Any,
        };
        let mut w = toy();
        w.joint = -0.15;
        assert!(open.holds(&w));
        w.joint = -0.14;
        assert!(!open.holds(&w), "strictly below");
        let on =
            ResolvedCheck::Joints { joints: vec![0], cmp: Comparison::Ge, value: 0.5, quantifier: Quantifier::All };
        w.joint = 0.5;
        assert!(on.holds(&w));
        assert!(goal_holds(&[on.clone(), ResolvedCheck::Always], &w));
        assert!(!goal_holds(&[on, open], &w));
    }

    #[test]
    fn an_unknown_name_is_named() {
        let checks = vec![GoalCheck::InSite { body: "milk_1".into(), site: "basket_region".into(), size: [0.1; 3] }];
        let err = resolve_goal(&checks, |k, n| (k == NameKind::Body && n == "milk_1").then_some(3)).unwrap_err();
        assert!(err.contains("basket_region"), "{err}");
    }
}

#[cfg(test)]
mod load_tests {
    use super::*;
    use crate::suite::{task, Suite};

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("cotbus-real-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(d.join("libero_goal/0")).unwrap();
        d
    }

    #[test]
    fn a_missing_task_names_its_file_and_the_setup_script() {
        let d = std::env::temp_dir().join("cotbus-real-nothing-here");
        let err = RealTask::load(&d, task(Suite::Goal, 0).unwrap()).unwrap_err().to_string();
        assert!(err.contains("libero_goal/0/task.json") && err.contains("setup-libero.sh"), "{err}");
    }

    #[test]
    fn a_broken_or_foreign_export_is_refused_with_the_reason() {
        let d = scratch("broken");
        let file = d.join("libero_goal/0/task.json");
        std::fs::write(&file, "{\"suite\": \"libero_goal\", \"index\": 0").unwrap();
        let err = RealTask::load(&d, task(Suite::Goal, 0).unwrap()).unwrap_err().to_string();
        assert!(err.contains("task.json") && err.contains("not a task export"), "{err}");
        // A well-formed file for another task (the wrong instruction) is refused too.
        let t = task(Suite::Goal, 0).unwrap();
        let robot = serde_json::json!({
            "arm_joints": vec!["j"; 7], "arm_actuators": vec!["a"; 7], "gripper_joints": ["f1", "f2"],
            "gripper_actuators": ["g1", "g2"], "eef_site": "s", "eef_body": "b", "kp": vec![150.0; 6], "kd": vec![24.5; 6],
            "input_max": vec![1.0; 6], "input_min": vec![-1.0; 6], "output_max": vec![0.05; 6], "output_min": vec![-0.05; 6],
            "nullspace_posture": vec![0.0; 7], "nullspace_kp": 10.0, "torque_low": vec![-80.0; 7], "torque_high": vec![80.0; 7],
            "gripper_speed": 0.01, "control_freq": 20.0, "model_timestep": 0.002,
            "initial_goal_ori": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        });
        let doc = |instruction: &str, width: usize| {
            serde_json::json!({
                "suite": "libero_goal", "index": 0, "name": t.name, "instruction": instruction,
                "bddl_language": "", "bddl_file": "", "goal": [{"check": "always"}], "robot": robot,
                "cameras": {"agentview": "agentview", "eye_in_hand": "robot0_eye_in_hand"},
                "nq": 2, "nv": 1, "init_states": vec![vec![0.0; width]], "scenes": {}
            })
            .to_string()
        };
        std::fs::write(&file, doc("put the bowl on the stove", 4)).unwrap();
        let err = RealTask::load(&d, t).unwrap_err().to_string();
        assert!(err.contains("put the bowl on the stove") && err.contains(&t.instruction), "{err}");
        std::fs::write(&file, doc(&t.instruction, 5)).unwrap();
        let err = RealTask::load(&d, t).unwrap_err().to_string();
        assert!(err.contains("init state 0 has 5 values, expected 4"), "{err}");
        std::fs::write(&file, doc(&t.instruction, 4)).unwrap();
        let real = RealTask::load(&d, t).unwrap();
        let err = real.scene_path(42).unwrap_err().to_string();
        assert!(err.contains("no scene for fixture seed 42"), "{err}");
        assert!(real.init_state(50).unwrap_err().to_string().contains("init state 50 asked, the task has 1"));
        let _ = std::fs::remove_dir_all(&d);
    }
}
