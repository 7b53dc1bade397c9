//! Matching the inputs of one control cycle that arrive on different services, by
//! (episode id, step). Bounded, so messages of an abandoned attempt do not pile up.

use std::collections::VecDeque;

/// Identifies one control cycle.
pub type CycleKey = (u64, u32);

/// Messages waiting for their partners, oldest first, at most `capacity` of them.
#[derive(Debug)]
pub struct Waiting<T> {
    items: VecDeque<(CycleKey, T)>,
    capacity: usize,
}

impl<T> Waiting<T> {
    /// An empty store holding at most `capacity` messages (the oldest is dropped beyond that).
    pub fn new(capacity: usize) -> Self {
        Self { items: VecDeque::with_capacity(capacity), capacity: capacity.max(1) }
    }

    /// Stores `value` for `key`, replacing an earlier one for the same key.
    pub fn put(&mut self, key: CycleKey, value: T) {
        self.items.retain(|(k, _)| *k != key);
        if self.items.len() == self.capacity {
            self.items.pop_front();
        }
        self.items.push_back((key, value));
    }

    /// Takes the message for `key`, if it is here.
    pub fn take(&mut self, key: CycleKey) -> Option<T> {
        let i = self.items.iter().position(|(k, _)| *k == key)?;
        self.items.remove(i).map(|(_, v)| v)
    }

    /// The message for `key`, if it is here, left in place.
    pub fn get(&self, key: CycleKey) -> Option<&T> {
        self.items.iter().find(|(k, _)| *k == key).map(|(_, v)| v)
    }

    /// Whether a message for `key` is here.
    pub fn has(&self, key: CycleKey) -> bool {
        self.items.iter().any(|(k, _)| *k == key)
    }

    /// Keys waiting, oldest first.
    pub fn keys(&self) -> Vec<CycleKey> {
        self.items.iter().map(|(k, _)| *k).collect()
    }
}

/// The services of a constellation, as announced on the lifecycle event (the event id).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Role {
    Simulator = 1,
    Reasoner = 2,
    Interceptor = 3,
    Actor = 4,
}

impl Role {
    /// All roles, in start order.
    pub const ALL: [Role; 4] = [Role::Simulator, Role::Reasoner, Role::Interceptor, Role::Actor];

    /// The binary of the role.
    pub fn binary(self) -> &'static str {
        match self {
            Role::Simulator => "cotbus-simulator",
            Role::Reasoner => "cotbus-reasoner",
            Role::Interceptor => "cotbus-interceptor",
            Role::Actor => "cotbus-actor",
        }
    }

    /// Short name.
    pub fn name(self) -> &'static str {
        &self.binary()["cotbus-".len()..]
    }

    /// Decodes a lifecycle event id.
    pub fn from_event(id: usize) -> Option<Role> {
        Role::ALL.into_iter().find(|r| *r as usize == id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_by_key_and_drops_the_oldest_beyond_capacity() {
        let mut w = Waiting::new(2);
        w.put((1, 0), "a");
        w.put((1, 10), "b");
        w.put((1, 0), "a2");
        assert_eq!(w.keys(), vec![(1, 10), (1, 0)]);
        w.put((2, 0), "c");
        assert!(!w.has((1, 10)));
        assert_eq!(w.take((1, 0)), Some("a2"));
        assert_eq!(w.take((1, 0)), None);
        assert_eq!(Role::from_event(3), Some(Role::Interceptor));
        assert_eq!(Role::Actor.name(), "actor");
    }
}
