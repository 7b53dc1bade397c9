//! Scenes written by the project from MuJoCo primitives: the objects' shapes, the gripper, the
//! basket, and the MJCF text of a task's scene.

use crate::suite::{Suite, Task};
use ipc_schema::entity::{self, EntityId};

/// Physics timestep (s). 25 substeps make one 20 Hz control step.
pub const TIMESTEP: f64 = 0.002;
/// Physics substeps per control step (20 Hz control).
pub const SUBSTEPS: usize = 25;
/// Opening of one finger from the closed position when the gripper is fully open (m).
pub const FINGER_OPEN: f64 = 0.055;
/// Vertical distance from the hand frame to the fingertips (m).
pub const FINGERTIP_DROP: f64 = 0.08;
/// Vertical distance from the hand frame to the middle of the fingers (m).
pub const FINGER_MID_DROP: f64 = 0.045;

/// Basket: outer half-extents (x, y), wall height, wall thickness (m).
pub const BASKET_HALF: [f64; 2] = [0.11, 0.08];
pub const BASKET_HEIGHT: f64 = 0.07;
pub const BASKET_WALL: f64 = 0.008;

/// The geometric primitive of an object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Half-extents (x, y, z).
    Box([f64; 3]),
    /// Radius, half-height.
    Cylinder(f64, f64),
}

impl Shape {
    /// Half-height: the object's centre sits this far above its support.
    pub fn half_height(&self) -> f64 {
        match *self {
            Shape::Box(h) => h[2],
            Shape::Cylinder(_, h) => h,
        }
    }

    /// Radius of the footprint's bounding circle.
    pub fn footprint_radius(&self) -> f64 {
        match *self {
            Shape::Box(h) => (h[0] * h[0] + h[1] * h[1]).sqrt(),
            Shape::Cylinder(r, _) => r,
        }
    }

    /// Half-extent across which the gripper closes, and whether that is the object's local y axis.
    pub fn grasp_half_width(&self) -> (f64, bool) {
        match *self {
            Shape::Box(h) if h[1] < h[0] => (h[1], true),
            Shape::Box(h) => (h[0], false),
            Shape::Cylinder(r, _) => (r, false),
        }
    }
}

/// How a graspable object looks and weighs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectSpec {
    pub shape: Shape,
    pub mass: f64,
    pub rgba: [f32; 4],
}

/// Shape, mass and colour of an object entity; `None` for fixtures and the basket.
pub fn object_spec(id: EntityId) -> Option<ObjectSpec> {
    let e = entity::get(id)?;
    let (shape, mass, rgba) = match e.key {
        "alphabet_soup" => (Shape::Cylinder(0.033, 0.045), 0.30, [0.80, 0.20, 0.15, 1.0]),
        "tomato_sauce" => (Shape::Cylinder(0.032, 0.045), 0.30, [0.85, 0.10, 0.10, 1.0]),
        "bbq_sauce" => (Shape::Cylinder(0.028, 0.065), 0.30, [0.40, 0.20, 0.10, 1.0]),
        "salad_dressing" => (Shape::Cylinder(0.028, 0.07), 0.30, [0.55, 0.70, 0.30, 1.0]),
        "ketchup" => (
            Shape::Box([0.025, 0.016, 0.065]),
            0.25,
            [0.90, 0.05, 0.05, 1.0],
        ),
        "milk" => (
            Shape::Box([0.028, 0.028, 0.07]),
            0.30,
            [0.95, 0.95, 0.95, 1.0],
        ),
        "orange_juice" => (
            Shape::Box([0.028, 0.028, 0.07]),
            0.30,
            [1.00, 0.60, 0.10, 1.0],
        ),
        "butter" => (
            Shape::Box([0.035, 0.018, 0.016]),
            0.12,
            [0.98, 0.90, 0.45, 1.0],
        ),
        "cream_cheese" => (
            Shape::Box([0.03, 0.02, 0.016]),
            0.12,
            [0.70, 0.80, 0.95, 1.0],
        ),
        "chocolate_pudding" => (
            Shape::Box([0.032, 0.022, 0.016]),
            0.12,
            [0.45, 0.25, 0.10, 1.0],
        ),
        _ => return None,
    };
    Some(ObjectSpec { shape, mass, rgba })
}

/// Why a task has no scene.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("suite {0} has no scene yet: this build simulates LIBERO-Object (the other suites are issue 3)")]
    UnsupportedSuite(Suite),
    #[error("task {suite} {task}: object {instance} has no shape in this build")]
    UnknownObject {
        suite: Suite,
        task: u32,
        instance: String,
    },
    #[error("task {suite} {task} has no basket")]
    NoBasket { suite: Suite, task: u32 },
}

/// Writes the MJCF of a task's scene. Objects start at the origin; [`crate::layout`] places them.
pub fn task_mjcf(task: &Task) -> Result<String, SceneError> {
    if task.suite != Suite::Object {
        return Err(SceneError::UnsupportedSuite(task.suite));
    }
    let basket = entity::by_key("basket");
    if !task.objects.iter().any(|o| Some(o.entity) == basket) {
        return Err(SceneError::NoBasket {
            suite: task.suite,
            task: task.index,
        });
    }
    let mut bodies = String::new();
    for item in &task.objects {
        if Some(item.entity) == basket {
            bodies.push_str(&basket_mjcf(&item.instance));
            continue;
        }
        let spec = object_spec(item.entity).ok_or_else(|| SceneError::UnknownObject {
            suite: task.suite,
            task: task.index,
            instance: item.instance.clone(),
        })?;
        let [r, g, b, a] = spec.rgba;
        let geom = match spec.shape {
            Shape::Box([x, y, z]) => format!(r#"type="box" size="{x} {y} {z}""#),
            Shape::Cylinder(rad, h) => format!(r#"type="cylinder" size="{rad} {h}""#),
        };
        bodies.push_str(&format!(
            r#"    <body name="{n}" pos="0 0 0.5">
      <freejoint name="{n}"/>
      <geom name="{n}" {geom} mass="{m}" rgba="{r} {g} {b} {a}" class="object"/>
    </body>
"#,
            n = item.instance,
            m = spec.mass,
        ));
    }
    Ok(format!(
        r#"<mujoco model="cotbus_{suite}_{task}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <size memory="8M"/>
  <visual><global offwidth="256" offheight="256"/></visual>
  <default>
    <geom condim="4" friction="1.0 0.01 0.0005" solref="0.004 1"/>
    <default class="object"><geom condim="6" friction="1.2 0.02 0.001"/></default>
    <default class="finger"><geom condim="6" friction="2.0 0.05 0.001" solref="0.004 1" rgba="0.15 0.15 0.15 1"/></default>
  </default>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="1 1 0.05" rgba="0.75 0.7 0.62 1"/>
    <camera name="agentview" pos="0.0 -0.75 0.65" xyaxes="1 0 0 0 0.6 0.8"/>
    <!-- The action moves this kinematic target; the hand follows it through a stiff weld, so the
         hand has real velocities and the fingers' friction can carry what they hold (a hand
         teleported as a mocap body has zero velocity to the contact solver and drops everything). -->
    <body name="hand_target" mocap="true" pos="0 -0.2 0.3"/>
    <body name="hand" pos="0 -0.2 0.3" gravcomp="1">
      <freejoint name="hand"/>
      <geom name="palm" type="box" size="0.065 0.016 0.01" mass="0.4" rgba="0.2 0.2 0.25 1"/>
      <camera name="wrist" pos="0 -0.05 0.0" xyaxes="1 0 0 0 0.5 0.87"/>
      <body name="finger_left" pos="0 0 -{FINGER_MID_DROP}" gravcomp="1">
        <joint name="finger_left" type="slide" axis="1 0 0" range="0 {FINGER_OPEN}" damping="4" armature="0.01"/>
        <geom name="finger_left" type="box" size="0.006 0.013 0.035" pos="0.006 0 0" mass="0.05" class="finger"/>
      </body>
      <body name="finger_right" pos="0 0 -{FINGER_MID_DROP}" gravcomp="1">
        <joint name="finger_right" type="slide" axis="-1 0 0" range="0 {FINGER_OPEN}" damping="4" armature="0.01"/>
        <geom name="finger_right" type="box" size="0.006 0.013 0.035" pos="-0.006 0 0" mass="0.05" class="finger"/>
      </body>
    </body>
{bodies}  </worldbody>
  <equality>
    <!-- The fingers move together, as a parallel gripper's do. -->
    <joint joint1="finger_left" joint2="finger_right"/>
    <weld name="hand_weld" body1="hand" body2="hand_target" solref="0.006 1" solimp="0.95 0.99 0.001"/>
  </equality>
  <contact>
    <exclude body1="hand" body2="finger_left"/>
    <exclude body1="hand" body2="finger_right"/>
  </contact>
  <actuator>
    <position name="finger_left" joint="finger_left" kp="1500" ctrlrange="0 {FINGER_OPEN}" forcerange="-40 40"/>
    <position name="finger_right" joint="finger_right" kp="1500" ctrlrange="0 {FINGER_OPEN}" forcerange="-40 40"/>
  </actuator>
</mujoco>
"#,
        suite = task.suite,
        task = task.index,
    ))
}

fn basket_mjcf(name: &str) -> String {
    let [hx, hy] = BASKET_HALF;
    let t = BASKET_WALL / 2.0;
    let hz = BASKET_HEIGHT / 2.0;
    format!(
        r#"    <body name="{name}" pos="0 0 0.5">
      <freejoint name="{name}"/>
      <geom name="{name}_bottom" type="box" size="{hx} {hy} {t}" pos="0 0 {t}" mass="0.6" rgba="0.55 0.38 0.2 1"/>
      <geom name="{name}_wall_front" type="box" size="{hx} {t} {hz}" pos="0 -{wy} {hz}" mass="0.15" rgba="0.55 0.38 0.2 1"/>
      <geom name="{name}_wall_back" type="box" size="{hx} {t} {hz}" pos="0 {wy} {hz}" mass="0.15" rgba="0.55 0.38 0.2 1"/>
      <geom name="{name}_wall_left" type="box" size="{t} {hy} {hz}" pos="-{wx} 0 {hz}" mass="0.15" rgba="0.55 0.38 0.2 1"/>
      <geom name="{name}_wall_right" type="box" size="{t} {hy} {hz}" pos="{wx} 0 {hz}" mass="0.15" rgba="0.55 0.38 0.2 1"/>
    </body>
"#,
        wx = hx - t,
        wy = hy - t,
    )
}
