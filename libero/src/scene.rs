//! Scenes written by the project from MuJoCo primitives: the objects' shapes, the fixtures
//! (cabinets with sliding drawers, a stove with a turning knob, a wine rack, a desk caddy, a
//! microwave with a hinged door), the gripper, and the MJCF text of a task's scene.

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

/// The bounding primitive of an object: what the expert grasps and the layout keeps apart.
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

/// How an object is built.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Build {
    /// One geom of the bounding shape.
    Solid,
    /// An open bowl: a floor disc and a ring of wall segments (things can be put in it).
    Bowl,
    /// The basket: a floor and four walls.
    Basket,
}

/// How a graspable object looks and weighs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectSpec {
    pub shape: Shape,
    pub build: Build,
    pub mass: f64,
    pub rgba: [f32; 4],
    /// Whether the gripper can pick it up (a plate is pushed, the basket is a container).
    pub graspable: bool,
}

/// Shape, mass and colour of an object entity; `None` for fixtures.
pub fn object_spec(id: EntityId) -> Option<ObjectSpec> {
    let e = entity::get(id)?;
    let solid = |shape, mass, rgba| ObjectSpec { shape, build: Build::Solid, mass, rgba, graspable: true };
    Some(match e.key {
        "alphabet_soup" => solid(Shape::Cylinder(0.033, 0.045), 0.30, [0.80, 0.20, 0.15, 1.0]),
        "tomato_sauce" => solid(Shape::Cylinder(0.032, 0.045), 0.30, [0.85, 0.10, 0.10, 1.0]),
        "bbq_sauce" => solid(Shape::Cylinder(0.028, 0.065), 0.30, [0.40, 0.20, 0.10, 1.0]),
        "salad_dressing" => solid(Shape::Cylinder(0.028, 0.07), 0.30, [0.55, 0.70, 0.30, 1.0]),
        "ketchup" => solid(Shape::Box([0.025, 0.016, 0.065]), 0.25, [0.90, 0.05, 0.05, 1.0]),
        "milk" => solid(Shape::Box([0.028, 0.028, 0.07]), 0.30, [0.95, 0.95, 0.95, 1.0]),
        "orange_juice" => solid(Shape::Box([0.028, 0.028, 0.07]), 0.30, [1.00, 0.60, 0.10, 1.0]),
        "butter" => solid(Shape::Box([0.035, 0.018, 0.016]), 0.12, [0.98, 0.90, 0.45, 1.0]),
        "cream_cheese" => solid(Shape::Box([0.03, 0.02, 0.016]), 0.12, [0.70, 0.80, 0.95, 1.0]),
        "chocolate_pudding" => solid(Shape::Box([0.032, 0.022, 0.016]), 0.12, [0.45, 0.25, 0.10, 1.0]),
        "glazed_rim_porcelain_ramekin" => solid(Shape::Cylinder(0.036, 0.02), 0.15, [0.92, 0.90, 0.85, 1.0]),
        "cookies" => solid(Shape::Box([0.05, 0.035, 0.02]), 0.15, [0.85, 0.55, 0.25, 1.0]),
        "wine_bottle" => solid(Shape::Cylinder(0.032, 0.1), 0.45, [0.15, 0.30, 0.15, 1.0]),
        "moka_pot" => solid(Shape::Cylinder(0.038, 0.05), 0.35, [0.55, 0.55, 0.60, 1.0]),
        "porcelain_mug" => solid(Shape::Cylinder(0.034, 0.04), 0.20, [0.97, 0.97, 0.97, 1.0]),
        "white_yellow_mug" => solid(Shape::Cylinder(0.034, 0.04), 0.20, [0.98, 0.88, 0.35, 1.0]),
        "red_coffee_mug" => solid(Shape::Cylinder(0.034, 0.04), 0.20, [0.75, 0.10, 0.10, 1.0]),
        "black_book" => solid(Shape::Box([0.05, 0.014, 0.065]), 0.20, [0.08, 0.08, 0.08, 1.0]),
        "chefmate_8_frypan" => {
            ObjectSpec { graspable: false, ..solid(Shape::Cylinder(0.075, 0.015), 0.6, [0.2, 0.2, 0.2, 1.0]) }
        }
        "plate" => {
            ObjectSpec { graspable: false, ..solid(Shape::Cylinder(0.07, 0.006), 0.25, [0.95, 0.95, 0.92, 1.0]) }
        }
        "akita_black_bowl" => {
            ObjectSpec { build: Build::Bowl, ..solid(Shape::Cylinder(0.044, 0.022), 0.2, [0.10, 0.10, 0.10, 1.0]) }
        }
        "basket" => ObjectSpec {
            build: Build::Basket,
            graspable: false,
            ..solid(Shape::Box([BASKET_HALF[0], BASKET_HALF[1], BASKET_HEIGHT / 2.0]), 1.2, [0.55, 0.38, 0.2, 1.0])
        },
        _ => return None,
    })
}

/// The fixture kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FixtureKind {
    Cabinet,
    Stove,
    WineRack,
    DeskCaddy,
    Microwave,
}

/// Cabinet geometry: width, depth, drawer pitch (m); drawers bottom, middle, top.
pub const CABINET_HALF: [f64; 2] = [0.12, 0.1];
pub const DRAWER_PITCH: f64 = 0.1;
/// A drawer's slide travel (open is negative: toward the robot) and its closed end stop.
pub const DRAWER_OPEN: f64 = -0.16;
pub const DRAWER_CLOSED_STOP: f64 = 0.01;
/// How far a drawer handle stands out of the drawer's face (its centre is half that plus the
/// face's half thickness in front of the face's centre).
pub const HANDLE_DEPTH: f64 = 0.03;
/// Offset of a handle's centre in front of its drawer face's centre plane.
pub const HANDLE_OFFSET: f64 = 0.006 + HANDLE_DEPTH / 2.0;
/// Drawers a cabinet has (bottom, middle, top).
pub const CABINET_DRAWERS: usize = 3;

/// Where the centre of a cabinet drawer's handle is, its drawer slid by `slide` (the drawer
/// joint's position): the expert grips it there, and the learned models see it there.
pub fn drawer_handle(f: &Fixture, drawer: usize, slide: f64) -> [f64; 3] {
    let face_y = f.pos[1] - CABINET_HALF[1] + slide;
    [f.pos[0], face_y - HANDLE_OFFSET, drawer_body_z(drawer) + HANDLE_RISE]
}

/// Height of a drawer body's origin (0 bottom, 2 top) above the cabinet's floor.
fn drawer_body_z(drawer: usize) -> f64 {
    drawer as f64 * DRAWER_PITCH + 0.055
}

/// Height of a handle's centre above its drawer body's origin.
const HANDLE_RISE: f64 = 0.01;

/// Height of the cabinet's top surface.
pub const CABINET_TOP: f64 = 3.0 * DRAWER_PITCH + 0.02;
/// Stove base half-extents and top height; knob position (stove frame) and lever length.
pub const STOVE_HALF: [f64; 2] = [0.1, 0.1];
pub const STOVE_TOP: f64 = 0.03;
pub const KNOB_POS: [f64; 3] = [0.07, -0.1, 0.05];
pub const KNOB_LEVER: f64 = 0.05;
/// Wine rack base half-extents and top height.
pub const RACK_HALF: [f64; 2] = [0.07, 0.07];
pub const RACK_TOP: f64 = 0.12;
/// Desk caddy half-extents and height.
pub const CADDY_HALF: [f64; 2] = [0.12, 0.1];
pub const CADDY_HEIGHT: f64 = 0.08;
/// Microwave outer half-extents, interior floor and ceiling heights, door width.
pub const MICROWAVE_HALF: [f64; 2] = [0.15, 0.12];
pub const MICROWAVE_FLOOR: f64 = 0.02;
pub const MICROWAVE_CEILING: f64 = 0.24;
pub const MICROWAVE_DOOR: f64 = 0.3;

/// A fixture of a scene: where it stands (fixtures are static, facing the robot, -y).
#[derive(Debug, Clone, PartialEq)]
pub struct Fixture {
    pub instance: String,
    pub entity: EntityId,
    pub kind: FixtureKind,
    pub pos: [f64; 2],
}

impl Fixture {
    /// Radius of its footprint's bounding circle (objects are kept outside it at reset), with the
    /// space a drawer or door sweeps.
    pub fn footprint_radius(&self) -> f64 {
        match self.kind {
            FixtureKind::Cabinet => 0.2,
            FixtureKind::Stove => 0.16,
            FixtureKind::WineRack => 0.11,
            FixtureKind::DeskCaddy => 0.17,
            FixtureKind::Microwave => 0.25,
        }
    }

    /// Its bounds on the table (x0, x1, y0, y1), with the space its drawers or door take when
    /// open, and its height: an item inside them is lifted clear of it before it is carried off.
    pub fn bounds(&self) -> ([f64; 4], f64) {
        let [x, y] = self.pos;
        match self.kind {
            FixtureKind::Cabinet => {
                ([x - 0.13, x + 0.13, y - CABINET_HALF[1] + DRAWER_OPEN - 0.06, y + 0.11], CABINET_TOP)
            }
            FixtureKind::Stove => ([x - 0.11, x + 0.11, y - 0.17, y + 0.11], STOVE_TOP + 0.03),
            FixtureKind::WineRack => ([x - 0.08, x + 0.08, y - 0.08, y + 0.08], RACK_TOP + 0.04),
            FixtureKind::DeskCaddy => ([x - 0.13, x + 0.13, y - 0.11, y + 0.11], CADDY_HEIGHT),
            FixtureKind::Microwave => ([x - 0.16, x + 0.16, y - 0.13, y + 0.13], MICROWAVE_CEILING + 0.02),
        }
    }

    /// Names of its articulated joints, in the order they appear in `Observation::fixture_qpos`.
    pub fn joints(&self) -> Vec<String> {
        let n = &self.instance;
        match self.kind {
            FixtureKind::Cabinet => ["bottom", "middle", "top"].iter().map(|d| format!("{n}_{d}")).collect(),
            FixtureKind::Stove => vec![format!("{n}_knob")],
            FixtureKind::Microwave => vec![format!("{n}_door")],
            FixtureKind::WineRack | FixtureKind::DeskCaddy => vec![],
        }
    }
}

fn fixture_kind(key: &str) -> Option<FixtureKind> {
    Some(match key {
        "wooden_cabinet" | "white_cabinet" => FixtureKind::Cabinet,
        "flat_stove" => FixtureKind::Stove,
        "wine_rack" => FixtureKind::WineRack,
        "desk_caddy" => FixtureKind::DeskCaddy,
        "microwave" => FixtureKind::Microwave,
        _ => return None,
    })
}

/// Where the fixtures of a task stand: fixed per scene, along the back of the table.
pub fn scene_fixtures(task: &Task) -> Vec<Fixture> {
    let kinds: Vec<(String, EntityId, FixtureKind)> = task
        .fixtures
        .iter()
        .filter_map(|f| Some((f.instance.clone(), f.entity, fixture_kind(entity::get(f.entity)?.key)?)))
        .collect();
    let has_stove = kinds.iter().any(|k| k.2 == FixtureKind::Stove);
    let slot = |kind: FixtureKind| -> [f64; 2] {
        match kind {
            FixtureKind::Cabinet => [-0.26, 0.24],
            FixtureKind::Stove => [0.24, 0.2],
            FixtureKind::WineRack => {
                // Beside the cabinet when there is no stove in the middle (LIBERO-10 task 3).
                if has_stove {
                    [0.0, 0.28]
                } else {
                    [0.2, 0.26]
                }
            }
            FixtureKind::DeskCaddy => [0.15, 0.2],
            FixtureKind::Microwave => [0.12, 0.22],
        }
    };
    kinds.into_iter().map(|(instance, entity, kind)| Fixture { instance, entity, kind, pos: slot(kind) }).collect()
}

/// Why a task has no scene.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("object {object}: no way to build a {detail}")]
    Build { object: String, detail: String },
    #[error("task {suite} {task}: object {instance} has no shape in this build")]
    UnknownObject { suite: Suite, task: u32, instance: String },
}

fn rgba(c: [f32; 4]) -> String {
    format!("{} {} {} {}", c[0], c[1], c[2], c[3])
}

/// The four walls of an open box (basket, rack rim, caddy): front and back span the width, left
/// and right the depth; `half` is the box's outer half-extents, `t` a wall's half thickness, `hz`
/// its half height, `z` its centre height; `attrs` go on every geom.
fn box_walls(half: [f64; 2], t: f64, hz: f64, z: f64, attrs: &str) -> String {
    let [hx, hy] = half;
    let (wx, wy) = (hx - t, hy - t);
    format!(
        r#"      <geom type="box" size="{hx} {t} {hz}" pos="0 -{wy} {z}" {attrs}/>
      <geom type="box" size="{hx} {t} {hz}" pos="0 {wy} {z}" {attrs}/>
      <geom type="box" size="{t} {hy} {hz}" pos="-{wx} 0 {z}" {attrs}/>
      <geom type="box" size="{t} {hy} {hz}" pos="{wx} 0 {z}" {attrs}/>
"#
    )
}

fn object_mjcf(name: &str, spec: &ObjectSpec) -> Result<String, SceneError> {
    let c = rgba(spec.rgba);
    let m = spec.mass;
    let geoms = match (spec.build, spec.shape) {
        (Build::Solid, Shape::Box([x, y, z])) => {
            format!(r#"      <geom name="{name}" type="box" size="{x} {y} {z}" mass="{m}" rgba="{c}" class="object"/>"#)
        }
        (Build::Solid, Shape::Cylinder(r, h)) => {
            format!(
                r#"      <geom name="{name}" type="cylinder" size="{r} {h}" mass="{m}" rgba="{c}" class="object"/>"#
            )
        }
        (Build::Bowl, Shape::Cylinder(r, h)) => {
            // Floor disc plus 10 wall segments around the rim.
            let mut g = format!(
                r#"      <geom name="{name}" type="cylinder" size="{} 0.004" pos="0 0 {}" mass="{}" rgba="{c}" class="object"/>"#,
                r * 0.75,
                -h + 0.004,
                m * 0.4
            );
            let n = 10;
            let seg = std::f64::consts::PI * r / n as f64;
            for k in 0..n {
                let a = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
                let (x, y) = ((r - 0.003) * a.cos(), (r - 0.003) * a.sin());
                // The walls stop 4 mm above the floor disc's underside, so only the disc touches
                // the table: 10 walls on the table would make 40 contacts a step.
                g.push_str(&format!(
                    "\n      <geom type=\"box\" size=\"0.003 {seg:.4} {hh:.4}\" pos=\"{x:.4} {y:.4} 0.002\" euler=\"0 0 {a:.4}\" mass=\"{mm:.4}\" rgba=\"{c}\" class=\"object\"/>",
                    hh = h - 0.002,
                    mm = m * 0.6 / n as f64
                ));
            }
            g
        }
        (Build::Basket, _) => {
            let [hx, hy] = BASKET_HALF;
            let t = BASKET_WALL / 2.0;
            let hz = BASKET_HEIGHT / 2.0;
            // The basket's frame is its centre, like every object's; the floor is at -hz.
            let floor = format!(
                r#"      <geom name="{name}_bottom" type="box" size="{hx} {hy} {t}" pos="0 0 {b}" mass="0.6" rgba="{c}"/>
"#,
                b = -hz + t
            );
            floor + box_walls(BASKET_HALF, t, hz, 0.0, &format!(r#"mass="0.15" rgba="{c}""#)).trim_end()
        }
        (build, shape) => {
            return Err(SceneError::Build { object: name.to_string(), detail: format!("{build:?} of a {shape:?}") });
        }
    };
    Ok(format!(
        "    <body name=\"{name}\" pos=\"0 0 0.5\">\n      <freejoint name=\"{name}\"/>\n{geoms}\n    </body>\n"
    ))
}

fn fixture_mjcf(f: &Fixture) -> String {
    let n = &f.instance;
    let [px, py] = f.pos;
    match f.kind {
        FixtureKind::Cabinet => {
            let [hx, hy] = CABINET_HALF;
            let wood = if n.starts_with("white") { "0.92 0.92 0.9 1" } else { "0.55 0.36 0.2 1" };
            let mut s = format!(
                r#"    <body name="{n}" pos="{px} {py} 0">
      <geom type="box" size="0.01 {hy} {h}" pos="-{sx} 0 {h}" rgba="{wood}" class="fixture"/>
      <geom type="box" size="0.01 {hy} {h}" pos="{sx} 0 {h}" rgba="{wood}" class="fixture"/>
      <geom type="box" size="{hx} 0.01 {h}" pos="0 {by} {h}" rgba="{wood}" class="fixture"/>
      <geom name="{n}_top_plate" type="box" size="{hx} {hy} 0.01" pos="0 0 {tz}" rgba="{wood}" class="fixture"/>
"#,
                h = CABINET_TOP / 2.0,
                sx = hx - 0.01,
                by = hy - 0.01,
                tz = CABINET_TOP - 0.01
            );
            for (i, d) in ["bottom", "middle", "top"].iter().enumerate() {
                let z = drawer_body_z(i);
                let shelf = i as f64 * DRAWER_PITCH + 0.005;
                s.push_str(&format!(
                    r#"      <geom type="box" size="{ix} {hy} 0.005" pos="0 0 {shelf}" rgba="{wood}" class="fixture"/>
      <body name="{n}_{d}" pos="0 0 {z}">
        <joint name="{n}_{d}" type="slide" axis="0 1 0" range="{DRAWER_OPEN} {DRAWER_CLOSED_STOP}" damping="8" frictionloss="0.5" armature="0.05"/>
        <geom type="box" size="{ix} 0.085 0.005" pos="0 0 -0.04" mass="0.3" rgba="{wood}" class="drawer"/>
        <geom type="box" size="0.005 0.085 0.035" pos="-{wx} 0 0" mass="0.05" rgba="{wood}" class="drawer"/>
        <geom type="box" size="0.005 0.085 0.035" pos="{wx} 0 0" mass="0.05" rgba="{wood}" class="drawer"/>
        <geom type="box" size="{ix} 0.005 0.035" pos="0 0.08 0" mass="0.05" rgba="{wood}" class="drawer"/>
        <geom name="{n}_{d}_face" type="box" size="{fx} 0.006 0.043" pos="0 -{fy} 0.003" mass="0.1" rgba="{wood}" class="drawer"/>
        <geom name="{n}_{d}_handle" type="box" size="0.012 {hh} 0.012" pos="0 -{hdy} {HANDLE_RISE}" mass="0.02" rgba="0.75 0.75 0.75 1" class="drawer"/>
      </body>
"#,
                    ix = hx - 0.025,
                    wx = hx - 0.03,
                    fx = hx - 0.012,
                    fy = hy,
                    hdy = hy + HANDLE_OFFSET,
                    hh = HANDLE_DEPTH / 2.0,
                ));
            }
            s.push_str("    </body>\n");
            s
        }
        FixtureKind::Stove => {
            let [hx, hy] = STOVE_HALF;
            let [kx, ky, kz] = KNOB_POS;
            format!(
                r#"    <body name="{n}" pos="{px} {py} 0">
      <geom type="box" size="{hx} {hy} {h}" pos="0 0 {h}" rgba="0.25 0.25 0.27 1" class="fixture"/>
      <geom name="{n}_burner" type="cylinder" size="0.06 0.002" pos="0 0 {bz}" rgba="0.5 0.1 0.05 1" class="fixture"/>
      <body name="{n}_knob" pos="{kx} {ky} {kz}">
        <joint name="{n}_knob" type="hinge" axis="0 0 1" range="0 1.6" damping="0.02" frictionloss="0.03" armature="0.001"/>
        <geom type="cylinder" size="0.012 0.012" mass="0.02" rgba="0.8 0.8 0.8 1" class="drawer"/>
        <geom name="{n}_lever" type="box" size="0.006 {lh} 0.008" pos="0 -{lh} 0" mass="0.01" rgba="0.8 0.8 0.8 1" class="drawer"/>
      </body>
    </body>
"#,
                h = STOVE_TOP / 2.0,
                bz = STOVE_TOP + 0.002,
                lh = KNOB_LEVER / 2.0,
            )
        }
        FixtureKind::WineRack => {
            let [hx, hy] = RACK_HALF;
            format!(
                r#"    <body name="{n}" pos="{px} {py} 0">
      <geom type="box" size="{hx} {hy} {h}" pos="0 0 {h}" rgba="0.45 0.28 0.15 1" class="fixture"/>
{rim}    </body>
"#,
                h = RACK_TOP / 2.0,
                rim = box_walls(RACK_HALF, 0.006, 0.02, RACK_TOP + 0.02, r#"rgba="0.45 0.28 0.15 1" class="fixture""#),
            )
        }
        FixtureKind::DeskCaddy => {
            let [hx, hy] = CADDY_HALF;
            let h = CADDY_HEIGHT / 2.0;
            format!(
                r#"    <body name="{n}" pos="{px} {py} 0">
      <geom type="box" size="{hx} {hy} 0.005" pos="0 0 0.005" rgba="0.6 0.5 0.4 1" class="fixture"/>
      <geom type="box" size="{hx} 0.005 {h}" pos="0 0 {h}" rgba="0.6 0.5 0.4 1" class="fixture"/>
{walls}    </body>
"#,
                walls = box_walls(CADDY_HALF, 0.005, h, h, r#"rgba="0.6 0.5 0.4 1" class="fixture""#),
            )
        }
        FixtureKind::Microwave => {
            let [hx, hy] = MICROWAVE_HALF;
            let wall = |size: String, pos: String| {
                format!("      <geom type=\"box\" size=\"{size}\" pos=\"{pos}\" rgba=\"0.85 0.85 0.88 1\" class=\"fixture\"/>\n")
            };
            let h = MICROWAVE_CEILING / 2.0 + 0.01;
            let mut s = format!("    <body name=\"{n}\" pos=\"{px} {py} 0\">\n");
            s.push_str(&wall(format!("{hx} {hy} 0.01"), "0 0 0.01".into()));
            s.push_str(&wall(format!("{hx} {hy} 0.01"), format!("0 0 {}", MICROWAVE_CEILING + 0.01)));
            s.push_str(&wall(format!("0.01 {hy} {h}"), format!("-{} 0 {h}", hx - 0.01)));
            s.push_str(&wall(format!("0.01 {hy} {h}"), format!("{} 0 {h}", hx - 0.01)));
            s.push_str(&wall(format!("{hx} 0.01 {h}"), format!("0 {} {h}", hy - 0.01)));
            s.push_str(&format!(
                r#"      <body name="{n}_door" pos="-{hx} -{dy} 0">
        <joint name="{n}_door" type="hinge" axis="0 0 1" range="-1.6 0" damping="0.3" frictionloss="0.05" armature="0.01"/>
        <geom name="{n}_door" type="box" size="{dh} 0.008 {dz}" pos="{dh} 0 {pz}" mass="0.4" rgba="0.2 0.2 0.22 1" class="drawer"/>
      </body>
    </body>
"#,
                dy = hy + 0.009,
                dh = MICROWAVE_DOOR / 2.0,
                // Kept clear of the table so the door swings without rubbing on it.
                dz = h - 0.004,
                pz = h + 0.004,
            ));
            s
        }
    }
}

/// Writes the MJCF of a task's scene. Objects start above the origin; [`crate::layout`] places
/// them at reset.
pub fn task_mjcf(task: &Task) -> Result<String, SceneError> {
    let mut bodies = String::new();
    for item in &task.objects {
        let spec = object_spec(item.entity).ok_or_else(|| SceneError::UnknownObject {
            suite: task.suite,
            task: task.index,
            instance: item.instance.clone(),
        })?;
        bodies.push_str(&object_mjcf(&item.instance, &spec)?);
    }
    let mut excludes = String::new();
    for f in scene_fixtures(task) {
        bodies.push_str(&fixture_mjcf(&f));
        let parts: Vec<String> = match f.kind {
            FixtureKind::Cabinet => ["bottom", "middle", "top"].iter().map(|d| format!("{}_{d}", f.instance)).collect(),
            FixtureKind::Stove => vec![format!("{}_knob", f.instance)],
            FixtureKind::Microwave => vec![format!("{}_door", f.instance)],
            FixtureKind::WineRack | FixtureKind::DeskCaddy => vec![],
        };
        for part in parts {
            excludes.push_str(&format!("    <exclude body1=\"{}\" body2=\"{part}\"/>\n", f.instance));
        }
    }
    let surface = if task.suite == Suite::Object { "floor" } else { "table" };
    Ok(format!(
        r#"<mujoco model="cotbus_{suite}_{task}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <size memory="16M"/>
  <visual><global offwidth="256" offheight="256"/><quality shadowsize="0"/></visual>
  <default>
    <geom condim="4" friction="1.0 0.01 0.0005" solref="0.004 1"/>
    <default class="object"><geom condim="6" friction="1.2 0.02 0.001"/></default>
    <default class="fixture"><geom condim="4" friction="0.8 0.01 0.0005"/></default>
    <!-- Drawers, knobs and doors never touch their own carcass (excluded below): the joint holds
         them. MuJoCo's parent filter does not apply, as a static fixture is welded to the world. -->
    <default class="drawer"><geom condim="4" friction="1.0 0.01 0.0005"/></default>
    <default class="finger"><geom condim="6" friction="2.0 0.05 0.001" solref="0.004 1" rgba="0.15 0.15 0.15 1"/></default>
  </default>
  <worldbody>
    <light pos="0 -0.3 1.5" dir="0 0.2 -1" directional="true"/>
    <geom name="{surface}" type="plane" size="1 1 0.05" rgba="0.75 0.7 0.62 1"/>
    <camera name="agentview" pos="0.0 -0.8 0.7" xyaxes="1 0 0 0 0.62 0.78"/>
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
    <exclude body1="finger_left" body2="finger_right"/>
{excludes}  </contact>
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_object_of_the_40_tasks_has_a_shape() {
        for t in crate::suite::all_tasks() {
            for o in &t.objects {
                assert!(object_spec(o.entity).is_some(), "{} task {}: {}", t.suite, t.index, o.instance);
            }
            for f in &t.fixtures {
                let key = entity::get(f.entity).unwrap().key;
                assert!(fixture_kind(key).is_some(), "{} task {}: fixture {key}", t.suite, t.index);
            }
        }
    }
}
