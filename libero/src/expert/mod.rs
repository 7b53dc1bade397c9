//! Scripted experts: plan an action chunk from an observation, using privileged state.
//!
//! Planning is stateless: the task's goal is turned into an ordered list of subgoals (open the
//! drawer, then put the bowl in it; put the mug in, then close the door), the first one the
//! observation shows undone is the current one, and its phase (approach, grasp, carry, release,
//! push) is read off the observation too. The 10 rows are planned against a kinematic prediction
//! of the hand, so a chunk that went wrong (a slip, a miss) is recovered from at the next boundary.
//!
//! The plan (subgoals, their order, where things go) is here; the motions that carry a subgoal
//! out, planned against the kinematic prediction of the hand, are in [`skills`].

mod skills;
use skills::{carry, door_skill, drawer_skill, knob_skill, pick_place, push_skill, Hand};

use crate::action::{NOOP, POS_SCALE, ROT_SCALE};
use crate::predicate::{
    self, articulation_holds, drawer_joint, inside_basket, region_box, resolve_place, table_region, FixtureRegion,
    Place, SceneView,
};
use crate::rotation::{quat_from_axis_angle, wrap_angle, yaw_of};
use crate::scene::{
    drawer_handle, object_spec, scene_fixtures, Fixture, Shape, BASKET_HEIGHT, CABINET_HALF, DRAWER_OPEN, DRAWER_PITCH,
    FINGERTIP_DROP, FINGER_OPEN, HANDLE_DEPTH, HANDLE_OFFSET, KNOB_LEVER, KNOB_POS, MICROWAVE_CEILING, MICROWAVE_DOOR,
    MICROWAVE_HALF, RACK_TOP, STOVE_TOP,
};
use crate::suite::{self, GoalPredicate, Suite, Task};
use ipc_schema::messages::{Observation, ACTION_DIM, ACTION_GRIPPER, CHUNK_LEN};

/// Where a scene item is, read from an observation slot.
#[derive(Debug, Clone, Copy)]
pub struct ItemState {
    pub pos: [f64; 3],
    pub yaw: f64,
    pub shape: Shape,
}

/// The item in observation slot `slot`, if it is an object.
pub fn item_state(obs: &Observation, slot: usize) -> Option<ItemState> {
    let e = obs.entities().get(slot)?;
    let q = e.quat.map(|v| v as f64);
    let shape = object_spec(e.entity).map(|s| s.shape)?;
    Some(ItemState { pos: e.pos.map(|v| v as f64), yaw: yaw_of(q), shape })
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

/// An observation seen as a scene, for the predicates' regions.
pub struct ObsScene<'a> {
    obs: &'a Observation,
    task: &'static Task,
    fixtures: Vec<Fixture>,
    joints: Vec<String>,
}

impl<'a> ObsScene<'a> {
    /// The scene of the observation's task, if it names one.
    pub fn new(obs: &'a Observation) -> Option<Self> {
        let task = suite::task(Suite::from_wire(obs.suite)?, obs.task).ok()?;
        let fixtures = scene_fixtures(task);
        let joints = fixtures.iter().flat_map(|f| f.joints()).collect();
        Some(Self { obs, task, fixtures, joints })
    }
}

impl ObsScene<'_> {
    /// The task of the observation.
    pub fn task(&self) -> &'static Task {
        self.task
    }
}

impl SceneView for ObsScene<'_> {
    fn fixtures(&self) -> &[Fixture] {
        &self.fixtures
    }
    fn joint(&self, name: &str) -> Option<f64> {
        let i = self.joints.iter().position(|j| j == name)?;
        self.obs.fixture_qpos.get(i).map(|v| *v as f64)
    }
    fn item_index(&self, instance: &str) -> Option<usize> {
        self.task.objects.iter().position(|o| o.instance == instance)
    }
    fn item_pos(&self, index: usize) -> [f64; 3] {
        self.obs.entities().get(index).map_or([0.0; 3], |e| e.pos.map(|v| v as f64))
    }
}

/// Where a carried item goes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dest {
    pub xy: [f64; 2],
    /// Height of the item's bottom when it is let go.
    pub release_bottom: f64,
    /// Enter horizontally from the front (the microwave has a roof).
    pub front_entry: bool,
    /// Heading the item must have when let go (the book into the caddy), modulo pi.
    pub yaw: Option<f64>,
}

/// One step of a task's plan.
#[derive(Debug, Clone, PartialEq)]
pub enum Subgoal {
    PickPlace { item: usize, dest: Dest, place: Place },
    OpenDrawer { fixture: usize, drawer: usize },
    CloseDrawer { fixture: usize, drawer: usize },
    TurnKnob { fixture: usize },
    CloseDoor { fixture: usize },
    Push { item: usize, target: [f64; 2], place: Place },
}

fn offset_for(k: usize) -> [f64; 2] {
    // Items sharing a place are set side by side, a hand's width apart.
    if k.is_multiple_of(2) {
        [-0.045, -0.02]
    } else {
        [0.045, 0.02]
    }
}

/// Where an item is put down for a place, the `k`-th item going to that place.
/// Where the `k`-th item bound for `place` goes (`multi`: more than one item goes there).
pub fn dest_for(view: &ObsScene<'_>, place: &Place, k: usize, multi: bool) -> Option<Dest> {
    let off = if multi { offset_for(k) } else { [0.0, 0.0] };
    let plain = |xy: [f64; 2], release_bottom: f64| Dest { xy, release_bottom, front_entry: false, yaw: None };
    Some(match *place {
        Place::Object { index, contain } => {
            let p = view.item_pos(index);
            let spec = object_spec(view.obs.entities().get(index)?.entity)?;
            let top = p[2] + spec.shape.half_height();
            if contain {
                let floor = p[2] - BASKET_HEIGHT / 2.0;
                plain([p[0] + off[0], p[1]], floor + BASKET_HEIGHT + 0.015)
            } else {
                plain([p[0], p[1]], top + 0.008)
            }
        }
        Place::Fixture { index, region } => {
            let f = &view.fixtures[index];
            let b = region_box(view, f, region);
            let c = b.center();
            match region {
                FixtureRegion::CookRegion => plain([c[0] + off[0] * 0.8, c[1] + off[1] * 1.5], STOVE_TOP + 0.01),
                FixtureRegion::TopSide => plain([c[0], c[1] - 0.02], b.min[2] + 0.01),
                FixtureRegion::RackTop => plain([c[0], c[1]], RACK_TOP + 0.05),
                FixtureRegion::Drawer(d) => {
                    // Into the part of the open drawer that sticks out of the carcass.
                    let slide = view.joint(&drawer_joint(f, d)).unwrap_or(DRAWER_OPEN);
                    let y = f.pos[1] + slide - 0.085 + 0.045;
                    plain([c[0], y], d as f64 * DRAWER_PITCH + 0.1)
                }
                FixtureRegion::CaddyBack => Dest {
                    yaw: Some(0.0),
                    ..plain([c[0], (b.min[1] + b.max[1]) / 2.0], crate::scene::CADDY_HEIGHT + 0.012)
                },
                FixtureRegion::Heating => Dest { front_entry: true, ..plain([c[0], c[1] - 0.02], b.min[2] + 0.012) },
            }
        }
        Place::StoveFront { .. } | Place::RightOf { .. } => {
            let c = table_region(view, place)?.center();
            plain([c[0], c[1]], 0.008)
        }
    })
}

/// The plan of the observation's task: its subgoals in order, with whether each is done.
pub fn plan(view: &ObsScene<'_>) -> Vec<(Subgoal, bool)> {
    let obs = view.obs;
    let mut first = Vec::new();
    let mut last = Vec::new();
    let goal = &view.task.goal;
    let place_count = |name: &str| {
        goal.iter().filter(|p| matches!(p, GoalPredicate::On(_, b) | GoalPredicate::In(_, b) if b == name)).count()
    };
    let mut seen_place: Vec<String> = Vec::new();
    for p in goal {
        match p {
            GoalPredicate::On(a, b) | GoalPredicate::In(a, b) => {
                let (Some(item), Some(place)) = (view.item_index(a), resolve_place(view, b)) else { continue };
                let k = seen_place.iter().filter(|s| *s == b).count();
                seen_place.push(b.clone());
                let held = holds_slot(obs, item);
                let spec = object_spec(obs.entities().get(item).map_or(u32::MAX, |e| e.entity));
                let there = placed(view, item, &place);
                if let Place::Fixture { index, region: FixtureRegion::Drawer(d) } = place {
                    // The drawer must be open to put something in; once it is in, the drawer
                    // may close (it is the next subgoal in "... and close it").
                    let open = GoalPredicate::Open(b.clone());
                    let is_open = articulation_holds(view, &open).unwrap_or(false);
                    first.push((Subgoal::OpenDrawer { fixture: index, drawer: d }, is_open || (there && !held)));
                }
                if spec.is_some_and(|s| !s.graspable) {
                    let Some(target) = table_region(view, &place).map(|b| b.center()) else { continue };
                    first.push((Subgoal::Push { item, target: [target[0], target[1]], place }, there));
                } else if let Some(dest) = dest_for(view, &place, k, place_count(b) > 1) {
                    first.push((Subgoal::PickPlace { item, dest, place }, there && !held));
                }
            }
            GoalPredicate::Open(x) => {
                if let Some(Place::Fixture { index, region: FixtureRegion::Drawer(d) }) = resolve_place(view, x) {
                    first.push((
                        Subgoal::OpenDrawer { fixture: index, drawer: d },
                        articulation_holds(view, p).unwrap_or(false),
                    ));
                }
            }
            GoalPredicate::Close(x) => {
                let done = articulation_holds(view, p).unwrap_or(false);
                if let Some(Place::Fixture { index, region: FixtureRegion::Drawer(d) }) = resolve_place(view, x) {
                    last.push((Subgoal::CloseDrawer { fixture: index, drawer: d }, done));
                } else if let Some(index) = view.fixtures.iter().position(|f| &f.instance == x) {
                    last.push((Subgoal::CloseDoor { fixture: index }, done));
                }
            }
            GoalPredicate::TurnOn(x) => {
                if let Some(index) = view.fixtures.iter().position(|f| &f.instance == x) {
                    first.push((Subgoal::TurnKnob { fixture: index }, articulation_holds(view, p).unwrap_or(false)));
                }
            }
        }
    }
    settle_identical_items(view, &mut first);
    first.extend(last);
    first
}

/// Identical items bound for one place (LIBERO-10 8's two moka pots) are told apart only by the
/// goal's order, which a learned actor cannot see: it reads the object slots as a set, and two
/// slots of one entity look the same to it. So their order and their spots are chosen from what
/// it sees: the nearest to the hand goes first (the one held, once grasped), and each goes to the
/// spot farthest from the others (the free one, once the first is down). With goal-order spots,
/// the actor brought the second pot to the first one's spot and pressed it onto the first pot.
fn settle_identical_items(view: &ObsScene<'_>, first: &mut [(Subgoal, bool)]) {
    let entity = |item: usize| view.obs.entities().get(item).map(|e| e.entity);
    let reach = |item: usize| {
        let p = view.item_pos(item);
        (0..3).map(|k| (view.obs.eef_pos[k] as f64 - p[k]).powi(2)).sum::<f64>()
    };
    let gap = |a: [f64; 3], b: [f64; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
    let mut seen = vec![false; first.len()];
    for i in 0..first.len() {
        let Subgoal::PickPlace { item, ref place, .. } = first[i].0 else { continue };
        if seen[i] {
            continue;
        }
        let (kind, place) = (entity(item), place.clone());
        // (position in the plan, item, done) of every subgoal bringing an item of this kind here.
        let group: Vec<(usize, usize, bool)> = (i..first.len())
            .filter_map(|j| match &first[j] {
                (Subgoal::PickPlace { item, place: q, .. }, done) if entity(*item) == kind && *q == place => {
                    Some((j, *item, *done))
                }
                _ => None,
            })
            .collect();
        group.iter().for_each(|&(j, ..)| seen[j] = true);
        if group.len() < 2 {
            continue;
        }
        // Never empty: these subgoals exist because `dest_for` gave their place a spot.
        let spots: Vec<Dest> = (0..group.len()).filter_map(|k| dest_for(view, &place, k, true)).collect();
        // Not yet done first, nearest to the hand first among them.
        let mut order: Vec<(usize, bool)> = group.iter().map(|&(_, item, done)| (item, done)).collect();
        order.sort_by(|a, b| a.1.cmp(&b.1).then(reach(a.0).total_cmp(&reach(b.0))));
        for (&(j, ..), (item, done)) in group.iter().zip(order) {
            let room = |d: &Dest| {
                group
                    .iter()
                    .filter(|g| g.1 != item)
                    .map(|g| gap(view.item_pos(g.1), d.xy))
                    .fold(f64::INFINITY, f64::min)
            };
            if let Some(dest) = spots.iter().copied().max_by(|a, b| room(a).total_cmp(&room(b))) {
                first[j] = (Subgoal::PickPlace { item, dest, place: place.clone() }, done);
            }
        }
    }
}

/// Whether item `item` sits at `place`, judged from positions (contacts are not observed).
fn placed(view: &ObsScene<'_>, item: usize, place: &Place) -> bool {
    let p = view.item_pos(item);
    match *place {
        Place::Object { index, contain: true } => {
            let e = &view.obs.entities()[index];
            inside_basket(p, e.pos.map(|v| v as f64), e.quat.map(|v| v as f64))
        }
        Place::Object { index, contain: false } => {
            let q = view.item_pos(index);
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() < predicate::ON_XY * 0.8 && p[2] > q[2]
        }
        Place::Fixture { index, region } => region_box(view, &view.fixtures[index], region).contains(p),
        Place::StoveFront { .. } | Place::RightOf { .. } => table_region(view, place).is_some_and(|b| {
            let c = b.center();
            (p[0] - c[0]).abs() < (b.max[0] - b.min[0]) / 2.0 * 0.6
                && (p[1] - c[1]).abs() < (b.max[1] - b.min[1]) / 2.0 * 0.6
        }),
    }
}

/// The expert for the observation's task. Holds still (gripper open) when the task is not one it
/// knows, or when every subgoal is done.
pub fn expert_chunk(obs: &Observation) -> [[f32; ACTION_DIM]; CHUNK_LEN] {
    let Some(view) = ObsScene::new(obs) else { return [NOOP; CHUNK_LEN] };
    match plan(&view).into_iter().find(|(_, done)| !done) {
        Some((subgoal, _)) => chunk_for_subgoal(&view, &subgoal),
        None => [NOOP; CHUNK_LEN],
    }
}

/// Plans 10 rows that bring the item in slot `target` to the object in slot `place` (into it
/// when it is a container such as the basket, onto it otherwise): the skill the CoT-faithful
/// decoder runs on whatever object the CoT names.
pub fn pick_and_place_chunk(obs: &Observation, target: usize, place: usize) -> [[f32; ACTION_DIM]; CHUNK_LEN] {
    let Some(view) = ObsScene::new(obs) else { return [NOOP; CHUNK_LEN] };
    let contain = obs
        .entities()
        .get(place)
        .and_then(|e| object_spec(e.entity))
        .is_some_and(|s| s.build == crate::scene::Build::Basket);
    let place = Place::Object { index: place, contain };
    match dest_for(&view, &place, 0, false) {
        Some(dest) => chunk_for_subgoal(&view, &Subgoal::PickPlace { item: target, dest, place }),
        None => [NOOP; CHUNK_LEN],
    }
}

/// The kinematic prediction of the hand over one chunk.
/// Whether the fingers are closed (on something or on nothing).
pub fn gripper_closed(obs: &Observation) -> bool {
    ((obs.gripper[0] + obs.gripper[1]) as f64) < 2.0 * FINGER_OPEN - 0.01
}

/// Plans the 10 rows of one subgoal.
pub fn chunk_for_subgoal(view: &ObsScene<'_>, subgoal: &Subgoal) -> [[f32; ACTION_DIM]; CHUNK_LEN] {
    let obs = view.obs;
    let mut hand = Hand::new(obs, view);
    match *subgoal {
        Subgoal::PickPlace { item, dest, ref place } => pick_place(view, &mut hand, item, dest, place),
        Subgoal::OpenDrawer { fixture, drawer } => drawer_skill(view, &mut hand, &view.fixtures[fixture], drawer, true),
        Subgoal::CloseDrawer { fixture, drawer } => {
            drawer_skill(view, &mut hand, &view.fixtures[fixture], drawer, false)
        }
        Subgoal::TurnKnob { fixture } => knob_skill(view, &mut hand, &view.fixtures[fixture]),
        Subgoal::CloseDoor { fixture } => door_skill(view, &mut hand, &view.fixtures[fixture]),
        Subgoal::Push { item, target, .. } => push_skill(obs, &mut hand, item, target),
    }
    hand.finish()
}

/// One chunk of the carry phase alone: `item` held toward `dest` (`at_place`: it is already
/// where it belongs, so it is let go). For checking the skill on a given state.
pub fn carry_chunk(
    view: &ObsScene<'_>,
    item: &ItemState,
    dest: Dest,
    at_place: bool,
) -> [[f32; ACTION_DIM]; CHUNK_LEN] {
    let mut hand = Hand::new(view.obs, view);
    carry(view, &mut hand, item, dest, at_place);
    hand.finish()
}
