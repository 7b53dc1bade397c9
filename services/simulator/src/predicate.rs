//! Goal predicates with LIBERO's semantics, evaluated on the world every control step.

use crate::env::Env;
use crate::rotation::rotate;
use crate::scene::{BASKET_HALF, BASKET_WALL};
use crate::suite::GoalPredicate;

/// Height of the basket's containment box above its base (m): an item resting on the bottom, or
/// leaning against a wall, is inside; one held above the rim is not.
pub const BASKET_CONTAIN_TOP: f64 = 0.12;

/// Whether `point` lies inside the containment box of a basket at `basket_pos`/`basket_quat`.
pub fn inside_basket(point: [f64; 3], basket_pos: [f64; 3], basket_quat: [f64; 4]) -> bool {
    let inv = [
        basket_quat[0],
        -basket_quat[1],
        -basket_quat[2],
        -basket_quat[3],
    ];
    let d = [
        point[0] - basket_pos[0],
        point[1] - basket_pos[1],
        point[2] - basket_pos[2],
    ];
    let local = rotate(inv, d);
    local[0].abs() < BASKET_HALF[0] - BASKET_WALL
        && local[1].abs() < BASKET_HALF[1] - BASKET_WALL
        && local[2] > 0.0
        && local[2] < BASKET_CONTAIN_TOP
}

/// LIBERO's `In(a, b)`: a touches b and a's position is inside b's containment box.
pub fn in_holds(env: &Env, a: &str, region: &str) -> bool {
    let container = region.strip_suffix("_contain_region").unwrap_or(region);
    let (Some(ia), Some(ib)) = (env.item_index(a), env.item_index(container)) else {
        return false;
    };
    let (pa, _) = env.item_pose(ia);
    let (pb, qb) = env.item_pose(ib);
    inside_basket(pa, pb, qb) && env.items_touch(ia, ib)
}

/// Whether every predicate of the task's goal holds.
pub fn goal_holds(env: &Env) -> bool {
    env.task().goal.iter().all(|p| match p {
        GoalPredicate::In(a, b) => in_holds(env, a, b),
        // Only LIBERO-Object's scenes exist in this build, and its goals are all `In`; the other
        // predicates come with the other suites' fixtures (issue 3). A goal that cannot be
        // evaluated is never reported as reached.
        _ => false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::quat_from_yaw;

    #[test]
    fn containment_follows_the_basket_pose() {
        let at = [0.1, 0.05, 0.0];
        let flat = [1.0, 0.0, 0.0, 0.0];
        assert!(inside_basket([0.1, 0.05, 0.03], at, flat));
        assert!(inside_basket([0.1 + 0.09, 0.05, 0.03], at, flat));
        // Beyond the inner wall along x, above the containment box, below the base.
        assert!(!inside_basket([0.1 + 0.105, 0.05, 0.03], at, flat));
        assert!(!inside_basket([0.1, 0.05, 0.2], at, flat));
        assert!(!inside_basket([0.1, 0.05, -0.01], at, flat));
        // Turned by 90 degrees, the long side runs along y.
        let turned = quat_from_yaw(std::f64::consts::FRAC_PI_2);
        assert!(inside_basket([0.1, 0.05 + 0.09, 0.03], at, turned));
        assert!(!inside_basket([0.1 + 0.09, 0.05, 0.03], at, turned));
    }
}
