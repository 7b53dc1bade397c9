//! Goal predicates with LIBERO's semantics and thresholds (a drawer is open below -0.14, a door
//! below -1.3, the stove on from 0.5), evaluated on the world every control step: On, In, Open,
//! Close, TurnOn, and conjunctions of them.

use crate::rotation::rotate;
use crate::scene::{
    Fixture, FixtureKind, BASKET_HALF, BASKET_HEIGHT, BASKET_WALL, CABINET_HALF, CABINET_TOP, CADDY_HALF,
    MICROWAVE_CEILING, MICROWAVE_FLOOR, MICROWAVE_HALF, RACK_HALF, RACK_TOP, STOVE_HALF, STOVE_TOP,
};
use crate::suite::{GoalPredicate, Task};

/// Height of the basket's containment box above its floor (m): an item resting on the bottom, or
/// leaning on a wall, is inside; one held above the rim is not.
pub const BASKET_CONTAIN_TOP: f64 = 0.12;
/// `On(a, b)` for objects: horizontal distance of the centres below this (m).
pub const ON_XY: f64 = 0.03;
/// A drawer is open below this slide position, closed above the other.
pub const DRAWER_OPEN_BELOW: f64 = -0.14;
pub const DRAWER_CLOSED_ABOVE: f64 = 0.0;
/// The microwave door is open below this hinge angle, closed above the other.
pub const DOOR_OPEN_BELOW: f64 = -1.3;
pub const DOOR_CLOSED_ABOVE: f64 = -0.005;
/// The stove is on from this knob angle up.
pub const KNOB_ON_FROM: f64 = 0.5;

/// An axis-aligned box in some frame: (min, max) per axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegionBox {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl RegionBox {
    /// Whether `p` lies inside.
    pub fn contains(&self, p: [f64; 3]) -> bool {
        (0..3).all(|k| p[k] > self.min[k] && p[k] < self.max[k])
    }

    /// Centre of the box.
    pub fn center(&self) -> [f64; 3] {
        [0, 1, 2].map(|k| (self.min[k] + self.max[k]) / 2.0)
    }

    fn around(c: [f64; 2], half: [f64; 2], z: (f64, f64)) -> Self {
        Self { min: [c[0] - half[0], c[1] - half[1], z.0], max: [c[0] + half[0], c[1] + half[1], z.1] }
    }
}

/// Whether `point` lies inside the containment box of a basket centred at `basket_pos`.
pub fn inside_basket(point: [f64; 3], basket_pos: [f64; 3], basket_quat: [f64; 4]) -> bool {
    let inv = [basket_quat[0], -basket_quat[1], -basket_quat[2], -basket_quat[3]];
    let d = [point[0] - basket_pos[0], point[1] - basket_pos[1], point[2] - basket_pos[2]];
    let local = rotate(inv, d);
    let floor = -BASKET_HEIGHT / 2.0;
    local[0].abs() < BASKET_HALF[0] - BASKET_WALL
        && local[1].abs() < BASKET_HALF[1] - BASKET_WALL
        && local[2] > floor
        && local[2] < floor + BASKET_CONTAIN_TOP
}

/// What predicates need to know of a world: implemented by the simulated world and by an
/// observation (so the expert judges its subgoals with the same regions the simulator uses).
pub trait SceneView {
    /// The scene's fixtures.
    fn fixtures(&self) -> &[Fixture];
    /// Position of a fixture joint by name.
    fn joint(&self, name: &str) -> Option<f64>;
    /// Index (task object order) of an object instance.
    fn item_index(&self, instance: &str) -> Option<usize>;
    /// World position of object `index`.
    fn item_pos(&self, index: usize) -> [f64; 3];
}

/// What the goal predicates need beyond a [`SceneView`]: poses and contacts, which only a
/// simulated world (the simulator's MuJoCo world) can answer.
pub trait WorldView: SceneView {
    /// The task the world runs.
    fn task(&self) -> &Task;
    /// Position and orientation (w, x, y, z) of object `index`.
    fn item_pose(&self, index: usize) -> ([f64; 3], [f64; 4]);
    /// Whether objects `a` and `b` touch.
    fn items_touch(&self, a: usize, b: usize) -> bool;
    /// Whether object `item` touches fixture `fixture` (any of its bodies).
    fn item_touches_fixture(&self, item: usize, fixture: usize) -> bool;
}

/// What a goal names as the place: an object, or a region of a fixture or of the table.
#[derive(Debug, Clone, PartialEq)]
pub enum Place {
    /// An object of the scene (task object index); `contain`: its containment region.
    Object { index: usize, contain: bool },
    /// A region of a fixture (index into the scene's fixtures).
    Fixture { index: usize, region: FixtureRegion },
    /// The table in front of the stove.
    StoveFront { stove: usize },
    /// The table to the right of an object (the plate).
    RightOf { index: usize },
}

/// The regions fixtures have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FixtureRegion {
    CookRegion,
    TopSide,
    /// A drawer's inside: bottom, middle, top.
    Drawer(usize),
    RackTop,
    CaddyBack,
    Heating,
}

/// Resolves a BDDL place name (`basket_1_contain_region`, `wooden_cabinet_1_top_region`,
/// `main_table_stove_front_region`, `plate_1`) against the scene.
pub fn resolve_place(env: &dyn SceneView, name: &str) -> Option<Place> {
    if let Some(i) = env.item_index(name) {
        return Some(Place::Object { index: i, contain: false });
    }
    if let Some(obj) = name.strip_suffix("_contain_region") {
        if let Some(i) = env.item_index(obj) {
            return Some(Place::Object { index: i, contain: true });
        }
    }
    if name.ends_with("_stove_front_region") {
        let stove = env.fixtures().iter().position(|f| f.kind == FixtureKind::Stove)?;
        return Some(Place::StoveFront { stove });
    }
    if name.ends_with("_plate_right_region") {
        return Some(Place::RightOf { index: env.item_index("plate_1")? });
    }
    let (index, f) = env.fixtures().iter().enumerate().find(|(_, f)| name.starts_with(&format!("{}_", f.instance)))?;
    let suffix = &name[f.instance.len() + 1..];
    let region = match (f.kind, suffix) {
        (FixtureKind::Stove, "cook_region") => FixtureRegion::CookRegion,
        (FixtureKind::Cabinet, "top_side") => FixtureRegion::TopSide,
        (FixtureKind::Cabinet, "bottom_region") => FixtureRegion::Drawer(0),
        (FixtureKind::Cabinet, "middle_region") => FixtureRegion::Drawer(1),
        (FixtureKind::Cabinet, "top_region") => FixtureRegion::Drawer(2),
        (FixtureKind::WineRack, "top_region") => FixtureRegion::RackTop,
        (FixtureKind::DeskCaddy, "back_contain_region") => FixtureRegion::CaddyBack,
        (FixtureKind::Microwave, "heating_region") => FixtureRegion::Heating,
        _ => return None,
    };
    Some(Place::Fixture { index, region })
}

/// Name of a cabinet's drawer joint.
pub fn drawer_joint(f: &Fixture, drawer: usize) -> String {
    format!("{}_{}", f.instance, ["bottom", "middle", "top"][drawer.min(2)])
}

/// The world box of a fixture region (drawers move with their slide).
pub fn region_box(env: &dyn SceneView, f: &Fixture, region: FixtureRegion) -> RegionBox {
    let c = f.pos;
    match region {
        FixtureRegion::CookRegion => RegionBox::around(c, [0.07, 0.07], (STOVE_TOP, STOVE_TOP + 0.15)),
        FixtureRegion::TopSide => RegionBox::around(c, CABINET_HALF, (CABINET_TOP, CABINET_TOP + 0.2)),
        FixtureRegion::Drawer(d) => {
            let slide = env.joint(&drawer_joint(f, d)).unwrap_or(0.0);
            let z0 = d as f64 * crate::scene::DRAWER_PITCH + 0.02;
            RegionBox::around([c[0], c[1] + slide], [CABINET_HALF[0] - 0.03, 0.085], (z0, z0 + 0.09))
        }
        FixtureRegion::RackTop => {
            RegionBox::around(c, [RACK_HALF[0] - 0.01, RACK_HALF[1] - 0.01], (RACK_TOP, RACK_TOP + 0.3))
        }
        FixtureRegion::CaddyBack => RegionBox {
            min: [c[0] - CADDY_HALF[0] + 0.01, c[1] + 0.005, 0.0],
            max: [c[0] + CADDY_HALF[0] - 0.01, c[1] + CADDY_HALF[1] - 0.01, 0.2],
        },
        FixtureRegion::Heating => RegionBox::around(
            c,
            [MICROWAVE_HALF[0] - 0.02, MICROWAVE_HALF[1] - 0.02],
            (MICROWAVE_FLOOR, MICROWAVE_CEILING),
        ),
    }
}

/// The world box of a table region.
pub fn table_region(env: &dyn SceneView, place: &Place) -> Option<RegionBox> {
    match *place {
        Place::StoveFront { stove } => {
            let s = env.fixtures().get(stove)?;
            Some(RegionBox::around([s.pos[0], s.pos[1] - STOVE_HALF[1] - 0.13], [0.09, 0.07], (-0.01, 0.2)))
        }
        Place::RightOf { index } => {
            let p = env.item_pos(index);
            Some(RegionBox::around([p[0] + 0.16, p[1]], [0.06, 0.07], (-0.01, 0.2)))
        }
        _ => None,
    }
}

/// LIBERO's `On(a, place)`.
pub fn on_holds<W: WorldView>(env: &W, a: &str, place: &str) -> bool {
    let (Some(ia), Some(place)) = (env.item_index(a), resolve_place(env, place)) else {
        return false;
    };
    let (pa, _) = env.item_pose(ia);
    match place {
        Place::Object { index: ib, .. } => {
            let (pb, _) = env.item_pose(ib);
            let dxy = ((pa[0] - pb[0]).powi(2) + (pa[1] - pb[1]).powi(2)).sqrt();
            pb[2] <= pa[2] && dxy < ON_XY && env.items_touch(ia, ib)
        }
        Place::Fixture { index, region } => region_box(env, &env.fixtures()[index], region).contains(pa),
        Place::StoveFront { .. } | Place::RightOf { .. } => table_region(env, &place).is_some_and(|b| b.contains(pa)),
    }
}

/// LIBERO's `In(a, place)`: a touches the container and lies inside its containment box.
pub fn in_holds<W: WorldView>(env: &W, a: &str, place: &str) -> bool {
    let (Some(ia), Some(place)) = (env.item_index(a), resolve_place(env, place)) else {
        return false;
    };
    let (pa, _) = env.item_pose(ia);
    match place {
        Place::Object { index: ib, .. } => {
            let (pb, qb) = env.item_pose(ib);
            inside_basket(pa, pb, qb) && env.items_touch(ia, ib)
        }
        Place::Fixture { index, region } => {
            region_box(env, &env.fixtures()[index], region).contains(pa) && env.item_touches_fixture(ia, index)
        }
        _ => false,
    }
}

/// Slide or hinge position of what an Open/Close/TurnOn names.
pub fn articulation(env: &dyn SceneView, name: &str) -> Option<(FixtureKind, f64)> {
    if let Some(Place::Fixture { index, region: FixtureRegion::Drawer(d) }) = resolve_place(env, name) {
        let f = &env.fixtures()[index];
        return Some((FixtureKind::Cabinet, env.joint(&drawer_joint(f, d))?));
    }
    let f = env.fixtures().iter().find(|f| f.instance == name)?;
    match f.kind {
        FixtureKind::Microwave => Some((f.kind, env.joint(&format!("{}_door", f.instance))?)),
        FixtureKind::Stove => Some((f.kind, env.joint(&format!("{}_knob", f.instance))?)),
        _ => None,
    }
}

/// Whether an Open/Close/TurnOn predicate holds for the joint positions of `view`; `None` for
/// the other predicates or a name the scene does not have.
pub fn articulation_holds(view: &dyn SceneView, p: &GoalPredicate) -> Option<bool> {
    Some(match p {
        GoalPredicate::Open(x) => match articulation(view, x)? {
            (FixtureKind::Cabinet, q) => q < DRAWER_OPEN_BELOW,
            (FixtureKind::Microwave, q) => q < DOOR_OPEN_BELOW,
            _ => false,
        },
        GoalPredicate::Close(x) => match articulation(view, x)? {
            (FixtureKind::Cabinet, q) => q > DRAWER_CLOSED_ABOVE,
            (FixtureKind::Microwave, q) => q > DOOR_CLOSED_ABOVE,
            _ => false,
        },
        GoalPredicate::TurnOn(x) => matches!(articulation(view, x)?, (FixtureKind::Stove, q) if q >= KNOB_ON_FROM),
        _ => return None,
    })
}

/// Whether one predicate holds now.
pub fn holds<W: WorldView>(env: &W, p: &GoalPredicate) -> bool {
    match p {
        GoalPredicate::On(a, b) => on_holds(env, a, b),
        GoalPredicate::In(a, b) => in_holds(env, a, b),
        _ => articulation_holds(env, p).unwrap_or(false),
    }
}

/// Whether every predicate of the task's goal holds.
pub fn goal_holds<W: WorldView>(env: &W) -> bool {
    env.task().goal.iter().all(|p| holds(env, p))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::quat_from_yaw;

    const UP: [f64; 4] = [1.0, 0.0, 0.0, 0.0];

    #[test]
    fn containment_follows_the_basket_pose() {
        let at = [0.1, 0.05, BASKET_HEIGHT / 2.0];
        assert!(inside_basket([0.1, 0.05, 0.03], at, UP));
        assert!(inside_basket([0.1 + 0.09, 0.05, 0.03], at, UP));
        assert!(!inside_basket([0.1 + 0.105, 0.05, 0.03], at, UP));
        assert!(!inside_basket([0.1, 0.05, 0.2], at, UP));
        assert!(!inside_basket([0.1, 0.05, -0.01], at, UP));
        let turned = quat_from_yaw(std::f64::consts::FRAC_PI_2);
        assert!(inside_basket([0.1, 0.05 + 0.09, 0.03], at, turned));
        assert!(!inside_basket([0.1 + 0.09, 0.05, 0.03], at, turned));
    }
}
