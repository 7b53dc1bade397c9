//! The MuJoCo world as the goal predicates see it.

use crate::env::Env;
use cotbus_libero::predicate::{SceneView, WorldView};
use cotbus_libero::scene::Fixture;
use cotbus_libero::suite::Task;

impl SceneView for Env {
    fn fixtures(&self) -> &[Fixture] {
        Env::fixtures(self)
    }
    fn joint(&self, name: &str) -> Option<f64> {
        self.joint_qpos(name)
    }
    fn item_index(&self, instance: &str) -> Option<usize> {
        Env::item_index(self, instance)
    }
    fn item_pos(&self, index: usize) -> [f64; 3] {
        self.item_pose(index).0
    }
}

impl WorldView for Env {
    fn task(&self) -> &Task {
        Env::task(self)
    }
    fn item_pose(&self, index: usize) -> ([f64; 3], [f64; 4]) {
        Env::item_pose(self, index)
    }
    fn items_touch(&self, a: usize, b: usize) -> bool {
        Env::items_touch(self, a, b)
    }
    fn item_touches_fixture(&self, item: usize, fixture: usize) -> bool {
        Env::item_touches_fixture(self, item, fixture)
    }
}
