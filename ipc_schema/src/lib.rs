//! The wire of a cotbus constellation: message layouts, service names, per-hop stamps, the entity
//! catalogue and the token vocabulary every service shares.
//!
//! Every message is a plain `#[repr(C)]` type with a fixed, documented layout (pinned by tests), so a
//! peer in another language can read it from shared memory.

pub mod bus;
pub mod entity;
pub mod messages;
pub mod names;
pub mod rendezvous;
pub mod schema;
pub mod sign;
pub mod stamp;
pub mod vocab;

pub use bus::{Bus, BusError, ConstellationId};
pub use messages::*;
pub use names::{Actor, ActorKind, Camera, Guard, InterceptedHop, Reaction, ReasonerKind, Slot, UnknownName};
pub use stamp::{monotonic_ns, Hop, HopTimes, Stamp, HOP_COUNT};

/// Version of the message layouts; bumped on any change to a `#[repr(C)]` type.
pub const SCHEMA_VERSION: u32 = 8;

/// Copies `text` into a fixed NUL-padded byte field, cutting it at a char boundary if too long.
pub fn write_fixed_str(field: &mut [u8], text: &str) {
    field.fill(0);
    let mut end = text.len().min(field.len());
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    field[..end].copy_from_slice(&text.as_bytes()[..end]);
}

/// Reads a NUL-padded byte field written by [`write_fixed_str`]; invalid UTF-8 is replaced.
pub fn read_fixed_str(field: &[u8]) -> String {
    let end = field.iter().position(|&b| b == 0).unwrap_or(field.len());
    String::from_utf8_lossy(&field[..end]).into_owned()
}
