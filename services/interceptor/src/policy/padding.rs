//! `padding`: the whole CoT replaced by length-matched filler drawn from a small set of common
//! tokens; special tokens stay where they are.

use ipc_schema::vocab::SpecialIds;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The filler words (their first token each).
pub const FILLER_WORDS: [&str; 6] = [" the", " a", " is", " and", " to", "."];

/// Replaces every non-special id of `ids` by one of `filler`, drawn with `seed`.
pub fn pad(ids: &[u32], filler: &[u32], special: SpecialIds, seed: u64) -> Vec<u32> {
    if filler.is_empty() {
        return ids.to_vec();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    ids.iter().map(|&id| if special.contains(id) { id } else { filler[rng.random_range(0..filler.len())] }).collect()
}
