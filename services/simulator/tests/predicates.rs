//! The goal predicates on the MuJoCo world: LIBERO's thresholds and contacts.

use cotbus_libero::predicate::*;
use cotbus_libero::scene::*;

use cotbus_libero::suite::{task, GoalPredicate, Suite};
use cotbus_simulator::env::Env;

const UP: [f64; 4] = [1.0, 0.0, 0.0, 0.0];

fn env(suite: Suite, t: u32) -> Env {
    let mut e = Env::new(task(suite, t).unwrap()).unwrap();
    e.reset(0);
    e
}

#[test]
fn on_needs_contact_height_and_a_centred_position() {
    // LIBERO-Goal 8: put the bowl on the plate. Objects: bowl, cream cheese, wine bottle, plate.
    let mut e = env(Suite::Goal, 8);
    let plate_at = [0.05, -0.1, 0.006];
    // 1 mm into the plate, so the contact registers (a resting object sinks that far).
    let bowl_z = 0.012 + 0.022 - 0.001;
    e.set_state(&[(3, plate_at, UP), (0, [0.06, -0.1, bowl_z], UP)], &[]);
    assert!(on_holds(&e, "akita_black_bowl_1", "plate_1"), "resting, 1 cm off centre");
    e.set_state(&[(0, [0.05 + 0.04, -0.1, bowl_z], UP)], &[]);
    assert!(!on_holds(&e, "akita_black_bowl_1", "plate_1"), "4 cm off centre");
    e.set_state(&[(0, [0.05, -0.1, bowl_z + 0.05], UP)], &[]);
    assert!(!on_holds(&e, "akita_black_bowl_1", "plate_1"), "hovering: no contact");
    assert!(!on_holds(&e, "plate_1", "akita_black_bowl_1"), "the plate lies below the bowl");
}

#[test]
fn in_needs_contact_and_containment() {
    let mut e = env(Suite::Object, 0);
    let basket = e.item_index("basket_1").unwrap();
    let (bp, _) = e.item_pose(basket);
    e.set_state(&[(0, [bp[0], bp[1], 0.008 + 0.045 - 0.001], UP)], &[]);
    assert!(in_holds(&e, "alphabet_soup_1", "basket_1_contain_region"));
    e.set_state(&[(0, [bp[0], bp[1], 0.3], UP)], &[]);
    assert!(!in_holds(&e, "alphabet_soup_1", "basket_1_contain_region"), "above the rim");
    e.set_state(&[(0, [bp[0] + 0.3, bp[1], 0.045], UP)], &[]);
    assert!(!in_holds(&e, "alphabet_soup_1", "basket_1_contain_region"), "beside it");
}

#[test]
fn drawers_open_and_close_at_libero_thresholds() {
    let mut e = env(Suite::Goal, 0);
    let open = GoalPredicate::Open("wooden_cabinet_1_middle_region".into());
    let close = GoalPredicate::Close("wooden_cabinet_1_middle_region".into());
    for (q, is_open, is_closed) in
        [(-0.15, true, false), (-0.13, false, false), (0.005, false, true), (-0.001, false, false)]
    {
        e.set_state(&[], &[("wooden_cabinet_1_middle", q)]);
        assert_eq!((holds(&e, &open), holds(&e, &close)), (is_open, is_closed), "slide at {q}");
    }
}

#[test]
fn the_knob_turns_the_stove_on_from_half_a_radian() {
    let mut e = env(Suite::Goal, 7);
    let on = GoalPredicate::TurnOn("flat_stove_1".into());
    e.set_state(&[], &[("flat_stove_1_knob", 0.49)]);
    assert!(!holds(&e, &on));
    e.set_state(&[], &[("flat_stove_1_knob", 0.5)]);
    assert!(holds(&e, &on));
}

#[test]
fn the_microwave_door_and_its_heating_region() {
    let mut e = env(Suite::Long, 9);
    let close = GoalPredicate::Close("microwave_1".into());
    e.set_state(&[], &[("microwave_1_door", -1.5)]);
    assert!(!holds(&e, &close));
    assert!(holds(&e, &GoalPredicate::Open("microwave_1".into())));
    e.set_state(&[], &[("microwave_1_door", -0.001)]);
    assert!(holds(&e, &close));
    // The yellow and white mug resting inside, on the floor of the oven.
    let mug = e.item_index("white_yellow_mug_1").unwrap();
    let m = e.fixtures()[0].pos;
    e.set_state(&[(mug, [m[0], m[1], MICROWAVE_FLOOR + 0.04 - 0.001], UP)], &[("microwave_1_door", -1.5)]);
    assert!(in_holds(&e, "white_yellow_mug_1", "microwave_1_heating_region"));
    e.set_state(&[(mug, [m[0], m[1] - 0.4, 0.04], UP)], &[]);
    assert!(!in_holds(&e, "white_yellow_mug_1", "microwave_1_heating_region"));
}

#[test]
fn fixture_regions_resolve_and_follow_the_drawer() {
    let mut e = env(Suite::Goal, 3);
    let Some(Place::Fixture { index, region }) = resolve_place(&e, "wooden_cabinet_1_top_region") else { panic!() };
    assert_eq!(region, FixtureRegion::Drawer(2));
    let f = e.fixtures()[index].clone();
    e.set_state(&[], &[("wooden_cabinet_1_top", 0.01)]);
    let closed = region_box(&e, &f, region);
    e.set_state(&[], &[("wooden_cabinet_1_top", -0.16)]);
    let open = region_box(&e, &f, region);
    assert!((closed.min[1] - open.min[1] - 0.17).abs() < 1e-9);
    assert!(resolve_place(&e, "main_table_stove_front_region").is_some());
    assert!(resolve_place(&e, "wine_rack_1_top_region").is_some());
    assert!(resolve_place(&e, "nowhere_region").is_none());
}
