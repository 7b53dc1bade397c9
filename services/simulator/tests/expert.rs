//! The scripted expert's plans and skills, run on the MuJoCo world.

use cotbus_libero::action::*;
use cotbus_libero::expert::*;
use cotbus_libero::predicate::*;
use cotbus_libero::rotation::{quat_from_axis_angle, yaw_of};
use cotbus_libero::scene::*;
use cotbus_libero::suite::{self, Suite};
use cotbus_simulator::env::Env;
use ipc_schema::messages::ACTION_GRIPPER;

fn plan_of(suite: Suite, t: u32) -> Vec<Subgoal> {
    let task = suite::task(suite, t).unwrap();
    let mut env = Env::new(task).unwrap();
    env.reset(0);
    let obs = env.observation(1, 100);
    let view = ObsScene::new(&obs).unwrap();
    plan(&view).into_iter().map(|(s, _)| s).collect()
}

#[test]
fn plans_put_prerequisites_first_and_closing_last() {
    // "open the top drawer and put the bowl inside": open, then place.
    let p = plan_of(Suite::Goal, 3);
    assert!(matches!(p[0], Subgoal::OpenDrawer { drawer: 2, .. }), "{p:?}");
    assert!(matches!(p[1], Subgoal::PickPlace { item: 0, .. }), "{p:?}");
    // "put the black bowl in the bottom drawer and close it": place, then close.
    let p = plan_of(Suite::Long, 3);
    assert!(matches!(p.last(), Some(Subgoal::CloseDrawer { drawer: 0, .. })), "{p:?}");
    // "put the mug in the microwave and close it".
    let p = plan_of(Suite::Long, 9);
    assert!(matches!(p[0], Subgoal::PickPlace { dest: Dest { front_entry: true, .. }, .. }), "{p:?}");
    assert!(matches!(p[1], Subgoal::CloseDoor { .. }), "{p:?}");
    // "push the plate to the front of the stove" is a push: the plate is too wide to grasp.
    assert!(matches!(plan_of(Suite::Goal, 5)[0], Subgoal::Push { .. }));
    assert!(matches!(plan_of(Suite::Goal, 7)[0], Subgoal::TurnKnob { .. }));
}

#[test]
fn fixture_skills_turn_a_twisted_hand_square_without_overshoot() {
    // Goal 0 opens a drawer, goal 7 turns the stove's knob: both start with the hand
    // turned by about 0.8 rad, and the chunk's turns must add up to bringing it back.
    for t in [0, 7] {
        let mut env = Env::new(suite::task(Suite::Goal, t).unwrap()).unwrap();
        env.reset(0);
        for _ in 0..2 {
            env.apply(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.8, -1.0]);
        }
        let obs = env.observation(1, 300);
        let yaw = yaw_of(quat_from_axis_angle(obs.eef_axis_angle.map(f64::from)));
        assert!(yaw > 0.4, "goal {t}: the hand turned only {yaw} rad");
        let turned: f64 = expert_chunk(&obs).iter().map(|r| r[5] as f64 * ROT_SCALE).sum();
        assert!((yaw + turned).abs() < 0.01, "goal {t}: hand at {yaw} rad, the chunk turns {turned}");
    }
}

#[test]
fn a_push_pressed_lower_than_planned_goes_on_pushing() {
    // Goal 5 pushes the plate. The expert descends behind it to the push height; a hand
    // then pressed 3 cm lower (where the learned actor ends up) is still told to push, not
    // to climb to the travel height and come round again, and the push still succeeds.
    let task = suite::task(Suite::Goal, 5).unwrap();
    let mut env = Env::new(task).unwrap();
    env.reset(0);
    let push_z = 0.004 + FINGERTIP_DROP;
    while (env.observation(1, 300).eef_pos[2] as f64 - push_z).abs() > 0.01 {
        assert!(env.step_count() < 100, "the expert never came down behind the plate");
        for row in expert_chunk(&env.observation(1, 300)).iter().take(2) {
            env.apply(row);
        }
    }
    for _ in 0..6 {
        env.apply(&[0.0, 0.0, -0.2, 0.0, 0.0, 0.0, 1.0]);
    }
    let obs = env.observation(1, 300);
    assert!((obs.eef_pos[2] as f64) < push_z - 0.02, "the hand was not pressed down: {:?}", obs.eef_pos);
    let Subgoal::Push { item, target, .. } = plan_of(Suite::Goal, 5)[0] else { unreachable!() };
    let plate = item_state(&obs, item).unwrap().pos;
    let u = [target[0] - plate[0], target[1] - plate[1]];
    let row = expert_chunk(&obs)[0];
    let toward = (row[0] as f64 * u[0] + row[1] as f64 * u[1]) / (u[0] * u[0] + u[1] * u[1]).sqrt();
    assert!(toward > 0.2 && row[2] < 0.2, "not a push: {row:?}");
    let out = cotbus_simulator::episode::run_episode(&mut env, 1, 300, |_, o| {
        Some(cotbus_simulator::episode::chunk_for(o, expert_chunk(o)))
    });
    assert!(out.unwrap().success);
}

#[test]
fn identical_items_go_nearest_first_each_to_the_spot_with_room() {
    // LIBERO-10 8 puts both moka pots on the stove: which goes first, and where, follows
    // from the scene (nearest to the hand; the spot farthest from the other pot), not from
    // the goal's order, which a learned actor cannot see.
    let mut env = Env::new(suite::task(Suite::Long, 8).unwrap()).unwrap();
    env.reset(3);
    let check = |env: &Env| -> (usize, bool) {
        let obs = env.observation(1, 520);
        let view = ObsScene::new(&obs).unwrap();
        let picks: Vec<(usize, Dest, Place, bool)> = plan(&view)
            .into_iter()
            .filter_map(|(s, done)| match s {
                Subgoal::PickPlace { item, dest, place } => Some((item, dest, place, done)),
                _ => None,
            })
            .collect();
        assert_eq!(picks.len(), 2);
        let (first, other) = (&picks[0], &picks[1]);
        let xy = |item: usize| {
            let p = view.item_pos(item);
            [p[0], p[1]]
        };
        let gap = |a: [f64; 2], b: [f64; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        let reach = |item: usize| {
            let p = view.item_pos(item);
            (0..3).map(|k| (obs.eef_pos[k] as f64 - p[k]).powi(2)).sum::<f64>()
        };
        if !first.3 && !other.3 {
            assert!(reach(first.0) <= reach(other.0), "the farther pot goes first");
        }
        let spots = [0, 1].map(|k| dest_for(&view, &first.2, k, true).unwrap().xy);
        assert!(gap(spots[0], spots[1]) > 0.05);
        let room = |spot: [f64; 2]| gap(spot, xy(other.0));
        assert!(room(first.1.xy) >= room(spots[0]).max(room(spots[1])) - 1e-9, "not the spot with room");
        (first.0, first.3)
    };
    let (pot, _) = check(&env);
    // Once that pot is down, the other one goes to the spot it left free.
    let out = cotbus_simulator::episode::run_episode(&mut env, 1, 520, |e, o| {
        let (next, done) = check(e);
        (next == pot && !done).then(|| cotbus_simulator::episode::chunk_for(o, expert_chunk(o)))
    });
    assert!(out.is_none(), "the first pot was never put down");
    let (next, done) = check(&env);
    assert!(next != pot && !done);
}

#[test]
fn a_held_item_already_at_its_place_is_let_go_where_it_is() {
    let mut env = Env::new(suite::task(Suite::Goal, 1).unwrap()).unwrap();
    env.reset(0);
    let obs = env.observation(1, 300);
    let view = ObsScene::new(&obs).unwrap();
    let item = item_state(&obs, 0).unwrap();
    let bottom = item.pos[2] - item.shape.half_height();
    // The planned spot is 3 cm off; the item rests at the release height.
    let dest = Dest { xy: [item.pos[0] + 0.03, item.pos[1]], release_bottom: bottom, front_entry: false, yaw: None };
    let rows_of = |at_place: bool| carry_chunk(&view, &item, dest, at_place);
    let let_go = rows_of(true);
    assert!(let_go[0][ACTION_GRIPPER] < 0.0, "{:?}", let_go[0]);
    assert!(let_go.iter().all(|r| r[2] >= 0.0), "letting go never presses down: {let_go:?}");
    // Not yet at its place, the same item is carried on (held, lifted toward the spot).
    let carried = rows_of(false);
    assert!(carried.iter().all(|r| r[ACTION_GRIPPER] > 0.0), "{carried:?}");
    assert!(carried[0][2] > 0.0, "{:?}", carried[0]);
}
