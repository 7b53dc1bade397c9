//! The catalogue of scene entities (LIBERO object and fixture types), shared by every service so an
//! entity id on the wire means the same thing everywhere.

/// Whether an entity is a movable object or a fixed fixture.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EntityKind {
    Object,
    Fixture,
}

/// One entity type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Entity {
    /// LIBERO's type name, as in `libero_tasks.json` (`alphabet_soup`, `wooden_cabinet`).
    pub key: &'static str,
    /// The words instructions and CoTs use for it ("alphabet soup", "cabinet").
    pub words: &'static str,
    pub kind: EntityKind,
    /// Other phrases that name it ("bowl" for the black bowl, "rack" for the wine rack).
    pub aliases: &'static [&'static str],
}

use EntityKind::{Fixture, Object};

/// Every entity type of the 40 LIBERO tasks; the index is the wire id. Append only.
pub const ENTITIES: &[Entity] = &[
    Entity { key: "alphabet_soup", words: "alphabet soup", kind: Object, aliases: &[] },
    Entity { key: "basket", words: "basket", kind: Object, aliases: &[] },
    Entity { key: "bbq_sauce", words: "bbq sauce", kind: Object, aliases: &[] },
    Entity { key: "butter", words: "butter", kind: Object, aliases: &[] },
    Entity { key: "chocolate_pudding", words: "chocolate pudding", kind: Object, aliases: &[] },
    Entity { key: "cream_cheese", words: "cream cheese", kind: Object, aliases: &[] },
    Entity { key: "ketchup", words: "ketchup", kind: Object, aliases: &[] },
    Entity { key: "milk", words: "milk", kind: Object, aliases: &[] },
    Entity { key: "orange_juice", words: "orange juice", kind: Object, aliases: &[] },
    Entity { key: "salad_dressing", words: "salad dressing", kind: Object, aliases: &[] },
    Entity { key: "tomato_sauce", words: "tomato sauce", kind: Object, aliases: &[] },
    Entity { key: "akita_black_bowl", words: "black bowl", kind: Object, aliases: &["bowl"] },
    Entity { key: "plate", words: "plate", kind: Object, aliases: &[] },
    Entity { key: "glazed_rim_porcelain_ramekin", words: "ramekin", kind: Object, aliases: &[] },
    Entity { key: "cookies", words: "cookie box", kind: Object, aliases: &["cookies"] },
    Entity { key: "wine_bottle", words: "wine bottle", kind: Object, aliases: &[] },
    Entity { key: "moka_pot", words: "moka pot", kind: Object, aliases: &["moka pots"] },
    Entity { key: "porcelain_mug", words: "white mug", kind: Object, aliases: &["white and black mug"] },
    Entity { key: "white_yellow_mug", words: "yellow and white mug", kind: Object, aliases: &[] },
    Entity { key: "red_coffee_mug", words: "red mug", kind: Object, aliases: &[] },
    Entity { key: "black_book", words: "book", kind: Object, aliases: &[] },
    Entity { key: "chefmate_8_frypan", words: "frying pan", kind: Object, aliases: &[] },
    Entity { key: "wooden_cabinet", words: "wooden cabinet", kind: Fixture, aliases: &["cabinet"] },
    Entity { key: "white_cabinet", words: "white cabinet", kind: Fixture, aliases: &["cabinet"] },
    Entity { key: "flat_stove", words: "stove", kind: Fixture, aliases: &[] },
    Entity { key: "wine_rack", words: "wine rack", kind: Fixture, aliases: &["rack"] },
    Entity { key: "desk_caddy", words: "caddy", kind: Fixture, aliases: &[] },
    Entity { key: "microwave", words: "microwave", kind: Fixture, aliases: &[] },
];

/// Wire id of an entity type.
pub type EntityId = u32;

/// Looks an entity type up by its LIBERO key.
pub fn by_key(key: &str) -> Option<EntityId> {
    ENTITIES.iter().position(|e| e.key == key).map(|i| i as EntityId)
}

/// The entity with wire id `id`, if it exists.
pub fn get(id: EntityId) -> Option<&'static Entity> {
    ENTITIES.get(id as usize)
}

/// Finds the entity an utterance names: the earliest of its [`mentions`] (whole words, longest
/// phrase first, so "black bowl" wins over "bowl" and "cream cheese box" still names the cream
/// cheese) that is among `candidates` (wire ids). Returns the id and the mention's byte offset.
pub fn find_mentioned(text: &str, candidates: &[EntityId]) -> Option<(EntityId, usize)> {
    mentions(text).into_iter().find(|m| candidates.contains(&m.entity)).map(|m| (m.entity, m.start))
}

/// Byte offset of the first whole-word occurrence of `phrase` in `haystack`.
pub fn find_words(haystack: &str, phrase: &str) -> Option<usize> {
    let is_word = |c: char| c.is_alphanumeric() || c == '_';
    let mut start = 0;
    while let Some(rel) = haystack[start..].find(phrase) {
        let at = start + rel;
        let end = at + phrase.len();
        let before_ok = haystack[..at].chars().next_back().is_none_or(|c| !is_word(c));
        let after_ok = haystack[end..].chars().next().is_none_or(|c| !is_word(c));
        if before_ok && after_ok {
            return Some(at);
        }
        start = at + haystack[at..].chars().next().map_or(1, char::len_utf8);
    }
    None
}

/// One mention: byte span and the entity it names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Mention {
    pub start: usize,
    pub end: usize,
    pub entity: EntityId,
}

/// All mentions in `text`, non-overlapping, the longest phrase winning where phrases overlap
/// ("black bowl" over "bowl", "yellow and white mug" over "white mug").
pub fn mentions(text: &str) -> Vec<Mention> {
    let lower = text.to_lowercase();
    // Lowercasing can change byte lengths outside ASCII; then offsets would not map back.
    if lower.len() != text.len() {
        return Vec::new();
    }
    let mut found = Vec::new();
    let mut by_length: Vec<(usize, &str)> = ENTITIES
        .iter()
        .enumerate()
        .flat_map(|(i, e)| std::iter::once((i, e.words)).chain(e.aliases.iter().map(move |a| (i, *a))))
        .collect();
    by_length.sort_by_key(|(_, w)| std::cmp::Reverse(w.len()));
    let mut taken = vec![false; text.len()];
    for (id, words) in by_length {
        let mut from = 0;
        while let Some(rel) = find_words(&lower[from..], words) {
            let start = from + rel;
            let end = start + words.len();
            if !taken[start..end].iter().any(|&t| t) {
                taken[start..end].iter_mut().for_each(|t| *t = true);
                found.push(Mention { start, end, entity: id as EntityId });
            }
            from = end;
        }
    }
    found.sort_by_key(|m| m.start);
    found
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_unique_and_found() {
        for (i, e) in ENTITIES.iter().enumerate() {
            assert_eq!(by_key(e.key), Some(i as EntityId), "{}", e.key);
        }
        assert_eq!(by_key("no_such_thing"), None);
    }

    #[test]
    fn every_libero_entity_type_is_catalogued() {
        let tasks: serde_json::Value = serde_json::from_str(include_str!("../../assets/libero_tasks.json")).unwrap();
        for suite in tasks.as_object().unwrap().values() {
            for task in suite.as_array().unwrap() {
                for item in task["objects"].as_array().unwrap().iter().chain(task["fixtures"].as_array().unwrap()) {
                    let ty = item.as_str().unwrap().split(" - ").nth(1).unwrap();
                    let is_surface = ty.ends_with("table") || ty == "floor";
                    assert!(is_surface || by_key(ty).is_some(), "{ty} is not in the catalogue");
                }
            }
        }
    }

    #[test]
    fn mentions_prefer_the_earliest_then_the_longest_phrase() {
        let soup = by_key("alphabet_soup").unwrap();
        let basket = by_key("basket").unwrap();
        let cheese = by_key("cream_cheese").unwrap();
        let text = "The immediate goal is to acquire the Alphabet Soup, then the basket.";
        assert_eq!(find_mentioned(text, &[basket, soup]).map(|m| m.0), Some(soup));
        assert_eq!(find_mentioned("put the cream cheese box in it", &[cheese]).map(|m| m.0), Some(cheese));
        // Whole words only: "milky" is not the milk.
        assert_eq!(find_words("a milky way", "milk"), None);
        assert_eq!(find_words("the milk.", "milk"), Some(4));
    }
}
