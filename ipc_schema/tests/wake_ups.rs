//! Receivers drain their listener once a wake-up, not once a message: a receive loop must still
//! return every message, leave no wake-up pending once it has returned `None` (or the next wait
//! would return at once, spuriously), and be woken by the next message sent after it.

use iceoryx2::prelude::CallbackProgression;
use ipc_schema::bus::{self, Bus, ConstellationId};
use ipc_schema::messages::{ActionChunk, TokenHeader};
use std::time::Duration;

/// Whether a wait on `listener` is woken within `timeout`.
fn woken(listener: &iceoryx2::port::listener::Listener<bus::Svc>, timeout: Duration) -> bool {
    let waitset = bus::new_waitset().unwrap();
    let _guard = bus::attach(&waitset, listener).unwrap();
    let mut fired = false;
    waitset
        .wait_and_process_once_with_timeout(
            |_| {
                fired = true;
                CallbackProgression::Stop
            },
            timeout,
        )
        .unwrap();
    fired
}

#[test]
fn a_receive_loop_returns_every_message_and_leaves_no_wake_up_behind() {
    let id = ConstellationId::new(&format!("twake-{}", std::process::id() % 1_000_000)).unwrap();
    {
        let bus = Bus::open(&id, "wakes").unwrap();
        let tokens = bus.token_outbox("cot", 8).unwrap();
        let cots = bus.token_inbox("cot").unwrap();
        let chunks = bus.outbox::<ActionChunk>("action").unwrap();
        let actions = bus.inbox::<ActionChunk>("action").unwrap();
        for step in 1..=3 {
            tokens.send(TokenHeader { step, ..TokenHeader::default() }, &[step]).unwrap();
            chunks.send(ActionChunk { step, ..ActionChunk::default() }).unwrap();
        }
        assert!(woken(cots.listener(), Duration::from_secs(5)), "three sends left no wake-up");
        let mut steps = Vec::new();
        while let Some((h, ids)) = cots.try_recv().unwrap() {
            assert_eq!(ids, vec![h.step]);
            steps.push(h.step);
        }
        assert_eq!(steps, [1, 2, 3]);
        let mut chunk_steps = Vec::new();
        while let Some(c) = actions.try_recv().unwrap() {
            chunk_steps.push(c.step);
        }
        assert_eq!(chunk_steps, [1, 2, 3]);
        assert!(!woken(cots.listener(), Duration::from_millis(50)), "a drained token inbox still wakes");
        assert!(!woken(actions.listener(), Duration::from_millis(50)), "a drained inbox still wakes");

        // The next message after the loop wakes its receiver, and is read.
        tokens.send(TokenHeader { step: 4, ..TokenHeader::default() }, &[4]).unwrap();
        assert!(woken(cots.listener(), Duration::from_secs(5)), "a message after the loop woke nobody");
        assert_eq!(cots.try_recv().unwrap().map(|(h, _)| h.step), Some(4));
        assert_eq!(cots.try_recv().unwrap(), None);
    }
    id.remove_leftovers();
    assert!(id.shm_files().is_empty());
}
