//! The CoT grammar on observations of the MuJoCo world: what the oracle writes and reads back.

use cotbus_libero::cot::*;
use cotbus_libero::expert;
use cotbus_simulator::{episode, suite, Env, Suite};
use ipc_schema::messages::Observation;

fn observe(suite: Suite, task: u32) -> (Env, Observation) {
    let mut env = Env::new(suite::task(suite, task).unwrap()).unwrap();
    env.reset(0);
    let obs = env.observation(1, 100);
    (env, obs)
}

#[test]
fn the_cot_says_what_is_where_and_the_subgoal() {
    let (_, obs) = observe(Suite::Object, 4);
    let cot = annotate(&obs, "pick up the ketchup and place it in the basket");
    assert!(cot.starts_with("The ketchup ("), "{cot}");
    assert!(cot.contains(") is on the table. The target basket ("), "{cot}");
    assert!(cot.contains("Other objects include a bbq sauce ("), "{cot}");
    assert!(cot.ends_with("The immediate goal is to acquire the ketchup."), "{cot}");
    assert_eq!(goal_sentence(&cot), Some("The immediate goal is to acquire the ketchup"));
}

#[test]
fn the_target_follows_the_instruction_it_was_given() {
    let (_, obs) = observe(Suite::Object, 4);
    // An entity-swapped instruction: the reasoning follows it to the milk.
    let cot = annotate(&obs, "pick up the milk and place it in the basket");
    assert!(cot.starts_with("The milk (") && cot.ends_with("acquire the milk."), "{cot}");
    let cot = annotate(&obs, "pick up the wine bottle and place it in the basket");
    assert!(cot.contains("names no object"), "{cot}");
}

#[test]
fn subgoals_follow_the_plan_in_order() {
    let (_, obs) = observe(Suite::Goal, 3);
    let cot = annotate(&obs, "open the top drawer and put the bowl inside");
    assert!(cot.ends_with("The immediate goal is to open the top drawer of the wooden cabinet."), "{cot}");
    let (_, obs) = observe(Suite::Goal, 7);
    assert!(annotate(&obs, "turn on the stove").ends_with("The immediate goal is to turn on the stove."));
    let (_, obs) = observe(Suite::Goal, 5);
    let cot = annotate(&obs, "push the plate to the front of the stove");
    assert!(cot.ends_with("push the plate to the front of the stove."), "{cot}");
}

#[test]
fn a_held_item_turns_the_subgoal_into_placing() {
    let (mut env, _) = observe(Suite::Object, 4);
    // Run the expert until it holds the ketchup.
    let mut held_cot = None;
    episode::run_episode(&mut env, 1, 100, |_, o| {
        if expert::holds_slot(o, 0) && held_cot.is_none() {
            held_cot = Some(annotate(o, "pick up the ketchup and place it in the basket"));
        }
        Some(episode::chunk_for(o, expert::expert_chunk(o)))
    });
    let cot = held_cot.expect("the expert grasps the ketchup");
    assert!(cot.starts_with("The ketchup is in the gripper."), "{cot}");
    assert!(cot.ends_with("The immediate goal is to place the ketchup in the basket."), "{cot}");
}
