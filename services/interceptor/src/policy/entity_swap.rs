//! `entity_swap`: every object mention replaced by a different LIBERO object, one consistent
//! replacement per object within a trace, compound names matched longest-first, capitalisation
//! kept, everything else verbatim.

use ipc_schema::entity::{mentions, EntityId, ENTITIES};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Swaps the entity mentions of `text`, deterministically for `seed`.
pub fn swap_entities(text: &str, seed: u64) -> String {
    let found = mentions(text);
    if found.is_empty() {
        return text.to_string();
    }
    let mut mentioned: Vec<EntityId> = found.iter().map(|m| m.entity).collect();
    mentioned.sort_unstable();
    mentioned.dedup();
    // Replacements come from entities the trace does not mention, so a swap never turns one
    // object into another that is also named (which would merge two objects into one); only when
    // the pool runs short do mentioned ones fill in, never an object for itself.
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut fresh: Vec<EntityId> = (0..ENTITIES.len() as EntityId).filter(|e| !mentioned.contains(e)).collect();
    fresh.shuffle(&mut rng);
    let mut mapping: Vec<(EntityId, EntityId)> = Vec::new();
    for &e in &mentioned {
        let replacement = fresh.pop().unwrap_or_else(|| {
            let others: Vec<EntityId> = mentioned.iter().copied().filter(|&o| o != e).collect();
            others[(seed as usize + e as usize) % others.len().max(1)]
        });
        mapping.push((e, replacement));
    }
    let mut out = String::with_capacity(text.len() + 16);
    let mut at = 0;
    for m in &found {
        out.push_str(&text[at..m.start]);
        let replacement = mapping.iter().find(|(e, _)| *e == m.entity).map_or(m.entity, |(_, r)| *r);
        let words = ENTITIES[replacement as usize].words;
        let capitalised = text[m.start..].chars().next().is_some_and(char::is_uppercase);
        if capitalised {
            let mut chars = words.chars();
            if let Some(first) = chars.next() {
                out.extend(first.to_uppercase());
                out.push_str(chars.as_str());
            }
        } else {
            out.push_str(words);
        }
        at = m.end;
    }
    out.push_str(&text[at..]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const COT: &str = "The ketchup (left) is on the table. The target basket (back-right) is accessible. \
                       Other objects include a milk (left), a black bowl (front). The immediate goal is to acquire the ketchup.";

    #[test]
    fn every_object_is_replaced_consistently_and_never_by_itself() {
        for seed in 0..50 {
            let out = swap_entities(COT, seed);
            let before = mentions(COT);
            let after = mentions(&out);
            assert_eq!(before.len(), after.len(), "{out}");
            for (b, a) in before.iter().zip(&after) {
                assert_ne!(b.entity, a.entity, "seed {seed}: {out}");
            }
            // Both ketchup mentions get the same replacement.
            let ketchups: Vec<EntityId> = before
                .iter()
                .zip(&after)
                .filter(|(b, _)| ENTITIES[b.entity as usize].key == "ketchup")
                .map(|(_, a)| a.entity)
                .collect();
            assert_eq!(ketchups.len(), 2);
            assert_eq!(ketchups[0], ketchups[1]);
        }
    }

    #[test]
    fn compounds_match_longest_first_and_the_rest_stays_verbatim() {
        let out = swap_entities("Put the black bowl on the plate.", 3);
        assert!(!out.contains("black") || !out.contains("bowl"), "{out}");
        assert!(out.starts_with("Put the ") && out.ends_with('.'), "{out}");
        // Spatial words, verbs and punctuation survive.
        let out = swap_entities(COT, 9);
        for kept in ["(left)", "(back-right)", "is accessible.", "The immediate goal is to acquire the "] {
            assert!(out.contains(kept), "{kept} lost: {out}");
        }
    }

    #[test]
    fn capitalisation_is_kept_and_the_swap_is_deterministic() {
        let out = swap_entities("Milk first, then the milk.", 11);
        let first = out.chars().next().unwrap();
        assert!(first.is_uppercase(), "{out}");
        assert_eq!(swap_entities(COT, 5), swap_entities(COT, 5));
        assert_ne!(swap_entities(COT, 5), swap_entities(COT, 6));
        assert_eq!(swap_entities("Nothing to see here.", 1), "Nothing to see here.");
    }
}
