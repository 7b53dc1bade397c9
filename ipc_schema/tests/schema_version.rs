//! Every receive checks the schema version: a message written by another version of the layouts
//! is dropped and counted, never read as this one; the next message of this version still is.

use ipc_schema::bus::{Bus, ConstellationId};
use ipc_schema::messages::{ActionChunk, TokenHeader};
use ipc_schema::SCHEMA_VERSION;

#[test]
fn a_message_of_another_schema_version_is_dropped_and_the_next_one_read() {
    let id = ConstellationId::new(&format!("tver-{}", std::process::id() % 1_000_000)).unwrap();
    {
        let bus = Bus::open(&id, "versions").unwrap();
        let out = bus.outbox::<ActionChunk>("action").unwrap();
        let inbox = bus.inbox::<ActionChunk>("action").unwrap();
        out.send(ActionChunk { schema_version: SCHEMA_VERSION - 1, step: 1, ..ActionChunk::default() }).unwrap();
        out.send(ActionChunk { step: 2, ..ActionChunk::default() }).unwrap();
        assert_eq!(inbox.try_recv().unwrap().map(|c| c.step), Some(2));
        assert_eq!(inbox.dropped(), 1);
        assert_eq!(inbox.try_recv().unwrap(), None);

        let tokens = bus.token_outbox("cot", 8).unwrap();
        let cots = bus.token_inbox("cot").unwrap();
        tokens.send(TokenHeader { schema_version: 0, step: 1, ..TokenHeader::default() }, &[1, 2]).unwrap();
        tokens.send(TokenHeader { step: 2, ..TokenHeader::default() }, &[3]).unwrap();
        assert_eq!(cots.try_recv().unwrap().map(|(h, ids)| (h.step, ids)), Some((2, vec![3])));
        assert_eq!(cots.dropped(), 1);
    }
    id.remove_leftovers();
    assert!(id.shm_files().is_empty());
}
