//! `shuffled`: the CoT's sentences permuted, each kept whole. A period ends a sentence only when
//! whitespace and a capital (or the end) follow and it is not part of a number ("0.5 m") or of a
//! common abbreviation ("e.g.", "approx.").

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const ABBREVIATIONS: [&str; 10] = ["e.g", "i.e", "etc", "approx", "vs", "mr", "dr", "no", "fig", "cf"];

/// The sentences of `text`, each with its trailing whitespace, so joining them restores `text`.
pub fn sentences(text: &str) -> Vec<&str> {
    let bytes = text.as_bytes();
    let mut out = Vec::new();
    let mut start = 0;
    let mut i = 0;
    while i < bytes.len() {
        let c = bytes[i];
        if c == b'.' || c == b'!' || c == b'?' {
            let mut j = i + 1;
            while j < bytes.len() && (bytes[j] == b'.' || bytes[j] == b'!' || bytes[j] == b'?' || bytes[j] == b'"') {
                j += 1;
            }
            let mut k = j;
            while k < bytes.len() && bytes[k].is_ascii_whitespace() {
                k += 1;
            }
            let at_end = k == bytes.len();
            let spaced = k > j;
            let next_upper = k < bytes.len() && (bytes[k].is_ascii_uppercase() || bytes[k].is_ascii_digit());
            let word_before =
                text[start..i].rsplit(|ch: char| ch.is_whitespace()).next().unwrap_or("").to_ascii_lowercase();
            let abbreviation = c == b'.' && ABBREVIATIONS.iter().any(|a| word_before.trim_start_matches('(') == *a);
            let decimal =
                c == b'.' && i > 0 && bytes[i - 1].is_ascii_digit() && j < bytes.len() && bytes[j].is_ascii_digit();
            if (at_end || (spaced && next_upper)) && !abbreviation && !decimal {
                out.push(&text[start..k]);
                start = k;
                i = k;
                continue;
            }
            i = j;
            continue;
        }
        i += 1;
    }
    if start < text.len() {
        out.push(&text[start..]);
    }
    out
}

/// `text` with its sentences in a seeded random order different from the original when there
/// are at least two different sentences.
pub fn shuffle_sentences(text: &str, seed: u64) -> String {
    let mut parts: Vec<String> = sentences(text).into_iter().map(|s| s.trim_end().to_string()).collect();
    let original = parts.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for _ in 0..8 {
        parts.shuffle(&mut rng);
        if parts != original {
            break;
        }
    }
    parts.join(" ")
}

/// `text` with its words in a seeded random order (the instruction is one sentence, so
/// `instr_shuffle` permutes its words).
pub fn shuffle_words(text: &str, seed: u64) -> String {
    let mut words: Vec<&str> = text.split_whitespace().collect();
    let original = words.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for _ in 0..8 {
        words.shuffle(&mut rng);
        if words != original {
            break;
        }
    }
    words.join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sentences_keep_decimals_and_abbreviations_whole() {
        let t = "Move 0.5 m to the left. Then grasp, e.g. the mug. Done!";
        assert_eq!(sentences(t), vec!["Move 0.5 m to the left. ", "Then grasp, e.g. the mug. ", "Done!"]);
        assert_eq!(sentences("no period at all"), vec!["no period at all"]);
    }

    #[test]
    fn shuffling_permutes_whole_sentences() {
        let t = "The ketchup (left) is on the table. The target basket (back-right) is accessible. The immediate goal is to acquire the ketchup.";
        let out = shuffle_sentences(t, 3);
        assert_ne!(out, t);
        let mut a: Vec<String> = sentences(t).iter().map(|s| s.trim().to_string()).collect();
        let mut b: Vec<String> = sentences(&out).iter().map(|s| s.trim().to_string()).collect();
        a.sort();
        b.sort();
        assert_eq!(a, b);
        assert_eq!(shuffle_sentences("One sentence only.", 3), "One sentence only.");
    }
}
