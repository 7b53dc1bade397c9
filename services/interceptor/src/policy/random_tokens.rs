//! `random_tokens{fraction}` (and `graded{fraction}`): exactly round(fraction x n) of the n
//! non-special positions get ids drawn uniformly from the whole vocabulary; special tokens are
//! never drawn and stay where they are; the token count is preserved.

use ipc_schema::vocab::SpecialIds;
use rand::seq::index::sample;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Replaces round(`fraction` x n) of the non-special positions of `ids`.
pub fn replace_random(ids: &[u32], fraction: f64, vocab_size: u32, special: SpecialIds, seed: u64) -> Vec<u32> {
    let positions: Vec<usize> = (0..ids.len()).filter(|&i| !special.contains(ids[i])).collect();
    let k = ((fraction.clamp(0.0, 1.0) * positions.len() as f64).round() as usize).min(positions.len());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = ids.to_vec();
    if vocab_size <= 3 {
        return out; // nothing but special tokens to draw from
    }
    for chosen in sample(&mut rng, positions.len(), k) {
        let id = loop {
            let id = rng.random_range(0..vocab_size);
            if !special.contains(id) {
                break id;
            }
        };
        out[positions[chosen]] = id;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const SP: SpecialIds = SpecialIds { think: 0, think_end: 1, action: 2 };

    #[test]
    fn exactly_the_rounded_fraction_of_positions_changes_at_most() {
        let ids: Vec<u32> = std::iter::once(0).chain(10..110).chain(std::iter::once(1)).collect();
        let out = replace_random(&ids, 0.25, 100_000, SP, 7);
        assert_eq!(out.len(), ids.len());
        assert_eq!((out[0], out[101]), (0, 1));
        // 25 positions drawn from 100 000 ids: a collision with the original id is negligible.
        assert_eq!(ids.iter().zip(&out).filter(|(a, b)| a != b).count(), 25);
        assert_eq!(replace_random(&ids, 0.0, 100_000, SP, 7), ids);
        assert_eq!(replace_random(&ids, 1.0, 100_000, SP, 7).iter().zip(&ids).filter(|(a, b)| a != b).count(), 100);
    }
}
