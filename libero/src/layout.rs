//! Initial states: 50 per task, generated deterministically from (suite, task, index), keeping
//! each task's spatial relations ("between the plate and the ramekin", "on the cookie box", "in
//! the top drawer"), and the choice of initial state for a (seed, episode) pair, as LIBERO's fixed
//! init files are used.

use crate::scene::{
    object_spec, scene_fixtures, Fixture, FixtureKind, CABINET_HALF, CABINET_TOP, DRAWER_CLOSED_STOP, DRAWER_OPEN,
    DRAWER_PITCH, STOVE_TOP,
};
use crate::suite::{Suite, Task};
use ipc_schema::entity;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Initial states per task, as in LIBERO.
pub const INIT_STATES_PER_TASK: u32 = 50;

/// Pose of one object at reset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    pub x: f64,
    pub y: f64,
    /// Height of the surface the object rests on (0: the table).
    pub z: f64,
    pub yaw: f64,
}

/// The initial state of a task: one placement per object (task object order) and the initial
/// positions of articulated fixture joints (by joint name; unnamed joints start closed).
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub init_index: u32,
    pub placements: Vec<Placement>,
    pub joints: Vec<(String, f64)>,
}

/// Clearance between the footprint circles of two items, and from fixtures.
const CLEARANCE: f64 = 0.035;

/// The area objects are scattered over, and the boxes kept free for fixtures (x0, x1, y0, y1),
/// including the space drawers and doors sweep.
struct Region {
    x: (f64, f64),
    y: (f64, f64),
    keep_out: Vec<[f64; 4]>,
}

fn keep_out(f: &Fixture) -> [f64; 4] {
    let [x, y] = f.pos;
    match f.kind {
        FixtureKind::Cabinet => [x - 0.14, x + 0.14, y - CABINET_HALF[1] - 0.24, y + 0.12],
        FixtureKind::Stove => [x - 0.12, x + 0.12, y - 0.22, y + 0.12],
        FixtureKind::WineRack => [x - 0.09, x + 0.09, y - 0.09, y + 0.09],
        FixtureKind::DeskCaddy => [x - 0.14, x + 0.14, y - 0.12, y + 0.12],
        // The open door points to the front-left; closing sweeps the quarter in front.
        FixtureKind::Microwave => [x - 0.2, x + 0.18, y - 0.45, y + 0.14],
    }
}

fn region(fixtures: &[Fixture]) -> Region {
    let y = if fixtures.is_empty() { (-0.2, 0.24) } else { (-0.22, 0.2) };
    Region { x: (-0.3, 0.3), y, keep_out: fixtures.iter().map(keep_out).collect::<Vec<_>>() }
}

impl Region {
    fn fits(&self, x: f64, y: f64, r: f64) -> bool {
        if x - r < self.x.0 || x + r > self.x.1 || y - r < self.y.0 || y + r > self.y.1 {
            return false;
        }
        self.keep_out.iter().all(|b| {
            let dx = (b[0] - x).max(0.0).max(x - b[1]);
            let dy = (b[2] - y).max(0.0).max(y - b[3]);
            (dx * dx + dy * dy).sqrt() > r + 0.01
        })
    }
}

fn radius(task: &Task, i: usize) -> f64 {
    object_spec(task.objects[i].entity).map_or(0.05, |s| s.shape.footprint_radius())
}

fn stream_seed(parts: &[u64]) -> u64 {
    // FNV-1a over the parts: stable across platforms and Rust versions, unlike `DefaultHasher`.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for p in parts {
        for b in p.to_le_bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

/// Where the instruction says the object to pick starts (LIBERO-Spatial's distinguishing part).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Relation {
    Free,
    Between(usize, usize),
    NextTo(usize),
    TableCenter,
    OnTopOf(usize),
    OnStove,
    OnCabinet,
    InTopDrawer,
}

fn index_of(task: &Task, key: &str) -> Option<usize> {
    let id = entity::by_key(key)?;
    task.objects.iter().position(|o| o.entity == id && o.instance_index == 0)
}

fn relation_of_first(task: &Task) -> Relation {
    if task.suite != Suite::Spatial {
        return Relation::Free;
    }
    let s = &task.instruction;
    let find = |words: &str| -> Option<usize> {
        let e = entity::ENTITIES.iter().find(|e| e.words == words)?;
        index_of(task, e.key)
    };
    if s.contains("between the plate and the ramekin") {
        if let (Some(a), Some(b)) = (find("plate"), find("ramekin")) {
            return Relation::Between(a, b);
        }
    }
    if s.contains("in the top drawer") {
        return Relation::InTopDrawer;
    }
    if s.contains("from table center") {
        return Relation::TableCenter;
    }
    if s.contains("on the stove") {
        return Relation::OnStove;
    }
    if s.contains("on the wooden cabinet") {
        return Relation::OnCabinet;
    }
    for (prefix, make) in [("next to the ", 0), ("on the ", 1)] {
        if let Some(rest) = s.split(" and place").next().and_then(|head| head.split(prefix).nth(1)) {
            if let Some(i) = find(rest.trim()) {
                return if make == 0 { Relation::NextTo(i) } else { Relation::OnTopOf(i) };
            }
        }
    }
    Relation::Free
}

/// The initial state `init_index` (0-49) of `task`. The object the instruction talks about is
/// placed by its relation; the others by rejection sampling (largest first), clear of one another
/// and of the fixtures.
pub fn initial_layout(task: &Task, init_index: u32) -> Layout {
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(&[task.suite as u64, task.index as u64, init_index as u64]));
    let fixtures = scene_fixtures(task);
    let area = region(&fixtures);
    let relation = relation_of_first(task);
    let joints = initial_joints(task, &fixtures, relation);
    let order = placement_order(task, relation);
    let anchored = relation != Relation::Free;
    let mut placed: Vec<(usize, Placement)> = Vec::with_capacity(order.len());
    // Rejection sampling, restarted from scratch when an item finds no room: the restarts keep
    // drawing from the same seeded stream, so the result stays a pure function of the index.
    'layout: for _restart in 0..1000 {
        placed.clear();
        'items: for &i in &order {
            let r = radius(task, i);
            for _attempt in 0..300 {
                let yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
                let free = Placement {
                    x: rng.random_range(area.x.0..area.x.1),
                    y: rng.random_range(area.y.0..area.y.1),
                    z: 0.0,
                    yaw,
                };
                let (p, on_something) = if i == 0 && anchored {
                    match anchored_spot(task, relation, &fixtures, &placed, free, &mut rng) {
                        Some(spot) => spot,
                        None => continue 'layout,
                    }
                } else {
                    (free, false)
                };
                let clear_of_others = placed.iter().all(|(j, q)| {
                    let d = ((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt();
                    d > r + radius(task, *j) + CLEARANCE
                        || (on_something && matches!(relation, Relation::OnTopOf(a) if a == *j))
                });
                if clear_of_others && (on_something || area.fits(p.x, p.y, r)) {
                    placed.push((i, p));
                    continue 'items;
                }
                if i == 0 && anchored && !matches!(relation, Relation::NextTo(_)) {
                    // A fixed spot that is taken: start over so the anchors move.
                    continue 'layout;
                }
            }
            continue 'layout;
        }
        break;
    }
    placed.sort_by_key(|(i, _)| *i);
    if task.suite == Suite::Long && task.index == 4 {
        // "the left plate" is plate_1: swap the two plates' spots if needed.
        order_left_right(task, &mut placed, "plate");
    }
    Layout { init_index, placements: placed.into_iter().map(|(_, p)| p).collect(), joints }
}

/// The fixtures' joint positions at the start: closed, except where the task starts open.
fn initial_joints(task: &Task, fixtures: &[Fixture], relation: Relation) -> Vec<(String, f64)> {
    let mut joints: Vec<(String, f64)> = Vec::new();
    for f in fixtures {
        for j in f.joints() {
            let closed = if f.kind == FixtureKind::Cabinet { DRAWER_CLOSED_STOP } else { 0.0 };
            joints.push((j, closed));
        }
    }
    let mut set_joint = |name: &str, v: f64| {
        if let Some(j) = joints.iter_mut().find(|(n, _)| n.ends_with(name)) {
            j.1 = v;
        }
    };
    if relation == Relation::InTopDrawer {
        set_joint("_top", DRAWER_OPEN);
    }
    // LIBERO-10: "put the black bowl in the bottom drawer ... and close it" starts with the drawer
    // open; "put the mug in the microwave and close it" with the door open.
    if task.suite == Suite::Long && task.index == 3 {
        set_joint("_bottom", DRAWER_OPEN);
    }
    if task.suite == Suite::Long && task.index == 9 {
        set_joint("_door", -1.5);
    }
    joints
}

/// The order objects are placed in, largest first. The object the relation is about goes last
/// when it is placed relative to other objects, first when its spot is fixed (table centre,
/// stove, cabinet, drawer).
fn placement_order(task: &Task, relation: Relation) -> Vec<usize> {
    let mut order: Vec<usize> = (0..task.objects.len()).collect();
    order.sort_by(|&a, &b| radius(task, b).total_cmp(&radius(task, a)));
    if relation != Relation::Free {
        order.retain(|&i| i != 0);
        if matches!(relation, Relation::Between(..) | Relation::NextTo(_) | Relation::OnTopOf(_)) {
            order.push(0);
        } else {
            order.insert(0, 0);
        }
    }
    order
}

fn placed_at(placed: &[(usize, Placement)], j: usize) -> Option<Placement> {
    placed.iter().find(|(k, _)| *k == j).map(|(_, p)| *p)
}

/// Where the relation puts the first object, given the draw `free` and what is placed, and
/// whether it rests on something; `None` when the spot cannot be had (the layout starts over).
fn anchored_spot(
    task: &Task,
    relation: Relation,
    fixtures: &[Fixture],
    placed: &[(usize, Placement)],
    free: Placement,
    rng: &mut ChaCha8Rng,
) -> Option<(Placement, bool)> {
    let r = radius(task, 0);
    match relation {
        Relation::Between(a, b) => {
            let (pa, pb) = (placed_at(placed, a)?, placed_at(placed, b)?);
            let gap = ((pa.x - pb.x).powi(2) + (pa.y - pb.y).powi(2)).sqrt();
            if gap < radius(task, a) + radius(task, b) + 2.0 * r + 2.0 * CLEARANCE {
                return None;
            }
            Some((Placement { x: (pa.x + pb.x) / 2.0, y: (pa.y + pb.y) / 2.0, ..free }, false))
        }
        Relation::NextTo(a) => {
            let pa = placed_at(placed, a)?;
            let d = radius(task, a) + r + CLEARANCE + 0.01;
            let ang: f64 = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            Some((Placement { x: pa.x + d * ang.cos(), y: pa.y + d * ang.sin(), ..free }, false))
        }
        Relation::TableCenter => Some((Placement { x: 0.0, y: -0.05, ..free }, false)),
        Relation::OnTopOf(a) => {
            let pa = placed_at(placed, a)?;
            let top = object_spec(task.objects[a].entity).map_or(0.0, |s| 2.0 * s.shape.half_height());
            Some((Placement { x: pa.x, y: pa.y, z: pa.z + top, ..free }, true))
        }
        Relation::OnStove => {
            let s = fixtures.iter().find(|f| f.kind == FixtureKind::Stove)?;
            Some((Placement { x: s.pos[0], y: s.pos[1], z: STOVE_TOP + 0.004, ..free }, true))
        }
        Relation::OnCabinet => {
            let c = fixtures.iter().find(|f| f.kind == FixtureKind::Cabinet)?;
            Some((Placement { x: c.pos[0], y: c.pos[1] - 0.02, z: CABINET_TOP, ..free }, true))
        }
        Relation::InTopDrawer => {
            let c = fixtures.iter().find(|f| f.kind == FixtureKind::Cabinet)?;
            // In the part of the open drawer that sticks out of the carcass.
            let y = c.pos[1] + DRAWER_OPEN - 0.035;
            Some((Placement { x: c.pos[0], y, z: 2.0 * DRAWER_PITCH + 0.02, ..free }, true))
        }
        Relation::Free => Some((free, false)),
    }
}

fn order_left_right(task: &Task, placed: &mut [(usize, Placement)], key: &str) {
    let Some(id) = entity::by_key(key) else {
        return;
    };
    let idx: Vec<usize> = task.objects.iter().enumerate().filter(|(_, o)| o.entity == id).map(|(i, _)| i).collect();
    if let [a, b] = idx[..] {
        if placed[a].1.x > placed[b].1.x {
            let (pa, pb) = (placed[a].1, placed[b].1);
            placed[a].1 = pb;
            placed[b].1 = pa;
        }
    }
}

/// Which initial state (seed, episode) uses: a seeded permutation of the 50, so the paper's seeds
/// 42, 123 and 456 pick different, reproducible episodes.
pub fn init_index_for(seed: u64, episode: u32) -> u32 {
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(&[0x1b3e_5eed, seed]));
    let mut perm: Vec<u32> = (0..INIT_STATES_PER_TASK).collect();
    for i in (1..perm.len()).rev() {
        let j = rng.random_range(0..=i);
        perm.swap(i, j);
    }
    perm[(episode % INIT_STATES_PER_TASK) as usize]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::suite::{all_tasks, task};

    #[test]
    fn layouts_are_deterministic_and_distinct() {
        let t = task(Suite::Object, 3).unwrap();
        assert_eq!(initial_layout(t, 7), initial_layout(t, 7));
        assert_ne!(initial_layout(t, 7), initial_layout(t, 8));
    }

    #[test]
    fn no_two_table_items_overlap_in_any_initial_state() {
        for t in all_tasks() {
            for k in 0..INIT_STATES_PER_TASK {
                let l = initial_layout(t, k);
                assert_eq!(l.placements.len(), t.objects.len(), "{} {} init {k}", t.suite, t.index);
                for a in 0..l.placements.len() {
                    for b in a + 1..l.placements.len() {
                        let (p, q) = (l.placements[a], l.placements[b]);
                        if p.z > 0.0 || q.z > 0.0 {
                            continue; // stacked on purpose ("on the ramekin")
                        }
                        let d = ((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt();
                        assert!(
                            d > radius(t, a) + radius(t, b),
                            "{} {} init {k}: {a} and {b} overlap",
                            t.suite,
                            t.index
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn spatial_relations_hold_in_every_initial_state() {
        let dist = |p: Placement, q: Placement| ((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt();
        for k in 0..INIT_STATES_PER_TASK {
            // Objects: bowl_1, bowl_2, cookies, ramekin, plate.
            let l = initial_layout(task(Suite::Spatial, 0).unwrap(), k);
            let (bowl, plate, ramekin) = (l.placements[0], l.placements[4], l.placements[3]);
            assert!((bowl.x - (plate.x + ramekin.x) / 2.0).abs() < 1e-9, "between");
            let l = initial_layout(task(Suite::Spatial, 3).unwrap(), k);
            assert!(dist(l.placements[0], l.placements[2]) < 1e-9 && l.placements[0].z > 0.0, "on the cookie box");
            let l = initial_layout(task(Suite::Spatial, 1).unwrap(), k);
            assert!(dist(l.placements[0], l.placements[3]) < 0.15, "next to the ramekin");
            let l = initial_layout(task(Suite::Spatial, 4).unwrap(), k);
            assert!(l.joints.iter().any(|(n, v)| n.ends_with("_top") && *v == DRAWER_OPEN), "top drawer open");
            let l = initial_layout(task(Suite::Long, 4).unwrap(), k);
            let plates: Vec<Placement> = task(Suite::Long, 4)
                .unwrap()
                .objects
                .iter()
                .zip(&l.placements)
                .filter(|(o, _)| o.instance.starts_with("plate"))
                .map(|(_, p)| *p)
                .collect();
            assert!(plates[0].x < plates[1].x, "plate_1 is the left plate");
        }
    }

    #[test]
    fn seeds_pick_reproducible_permutations() {
        let a: Vec<u32> = (0..50).map(|e| init_index_for(42, e)).collect();
        let b: Vec<u32> = (0..50).map(|e| init_index_for(42, e)).collect();
        let c: Vec<u32> = (0..50).map(|e| init_index_for(123, e)).collect();
        assert_eq!(a, b);
        assert_ne!(a, c);
        let mut sorted = a.clone();
        sorted.sort();
        assert_eq!(sorted, (0..50).collect::<Vec<_>>());
    }
}
