//! Initial states: 50 per task, generated deterministically from (suite, task, index), and the
//! choice of initial state for a (seed, episode) pair, as LIBERO's fixed init files are used.

use crate::scene::{object_spec, BASKET_HALF};
use crate::suite::Task;
use ipc_schema::entity;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Initial states per task, as in LIBERO.
pub const INIT_STATES_PER_TASK: u32 = 50;

/// Planar pose of one scene item at reset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// The initial state of a task: one placement per object, in the task's object order.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub init_index: u32,
    pub placements: Vec<Placement>,
}

/// Region of the floor objects are scattered over (x range, y range), metres.
const REGION_X: (f64, f64) = (-0.27, 0.27);
const REGION_Y: (f64, f64) = (-0.2, 0.24);
/// Clearance between the footprint circles of two items.
const CLEARANCE: f64 = 0.035;

fn footprint(task: &Task, i: usize) -> f64 {
    let e = task.objects[i].entity;
    if Some(e) == entity::by_key("basket") {
        (BASKET_HALF[0].powi(2) + BASKET_HALF[1].powi(2)).sqrt()
    } else {
        object_spec(e).map_or(0.05, |s| s.shape.footprint_radius())
    }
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

/// The initial state `init_index` (0-49) of `task`. Items are placed largest first by rejection
/// sampling, so no two overlap and each keeps clear of the others. The region holds every
/// LIBERO-Object scene with room to spare (a test checks all 500 initial states).
pub fn initial_layout(task: &Task, init_index: u32) -> Layout {
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(&[
        task.suite as u64,
        task.index as u64,
        init_index as u64,
    ]));
    let n = task.objects.len();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| footprint(task, b).total_cmp(&footprint(task, a)));
    let mut placed: Vec<(usize, Placement)> = Vec::with_capacity(n);
    // Rejection sampling, restarted from scratch when an item finds no room: the restarts keep
    // drawing from the same seeded stream, so the result stays a pure function of the index.
    'layout: loop {
        placed.clear();
        'items: for &i in &order {
            let r = footprint(task, i);
            for _attempt in 0..200 {
                let p = Placement {
                    x: rng.random_range(REGION_X.0 + r..REGION_X.1 - r),
                    y: rng.random_range(REGION_Y.0 + r..REGION_Y.1 - r),
                    yaw: rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
                };
                let clear = placed.iter().all(|(j, q)| {
                    let d = ((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt();
                    d > r + footprint(task, *j) + CLEARANCE
                });
                if clear {
                    placed.push((i, p));
                    continue 'items;
                }
            }
            continue 'layout;
        }
        break;
    }
    placed.sort_by_key(|(i, _)| *i);
    Layout {
        init_index,
        placements: placed.into_iter().map(|(_, p)| p).collect(),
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
    use crate::suite::{task, Suite};

    #[test]
    fn layouts_are_deterministic_and_distinct() {
        let t = task(Suite::Object, 3).unwrap();
        assert_eq!(initial_layout(t, 7), initial_layout(t, 7));
        assert_ne!(initial_layout(t, 7), initial_layout(t, 8));
    }

    #[test]
    fn no_two_items_overlap_in_any_initial_state() {
        for t in crate::suite::all_tasks()
            .iter()
            .filter(|t| t.suite == Suite::Object)
        {
            for k in 0..INIT_STATES_PER_TASK {
                let l = initial_layout(t, k);
                for a in 0..l.placements.len() {
                    for b in a + 1..l.placements.len() {
                        let (p, q) = (l.placements[a], l.placements[b]);
                        let d = ((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt();
                        assert!(
                            d > footprint(t, a) + footprint(t, b),
                            "task {} init {k}: {a} and {b} overlap",
                            t.index
                        );
                    }
                    let p = l.placements[a];
                    let inside = p.x > REGION_X.0
                        && p.x < REGION_X.1
                        && p.y > REGION_Y.0
                        && p.y < REGION_Y.1;
                    assert!(
                        inside,
                        "task {} init {k}: item {a} fell outside the region",
                        t.index
                    );
                }
            }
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
