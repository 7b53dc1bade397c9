//! `negation_flip`: spatial terms swapped with their antonyms (left/right, top/bottom, front/back,
//! above/below, forward/backward, open/close), each once: a first pass to placeholders, a second
//! to antonyms, so nothing flips back. Whole words only, also inside compounds ("top-left" ->
//! "bottom-right"), case kept. Up/down are not flipped, so phrasal verbs ("pick up") stay.

/// The antonym pairs.
pub const PAIRS: [(&str, &str); 6] = [
    ("left", "right"),
    ("top", "bottom"),
    ("front", "back"),
    ("above", "below"),
    ("forward", "backward"),
    ("open", "close"),
];

fn antonym(word: &str) -> Option<&'static str> {
    PAIRS.iter().find_map(|&(a, b)| {
        if word == a {
            Some(b)
        } else if word == b {
            Some(a)
        } else {
            None
        }
    })
}

fn with_case_of(template: &str, word: &str) -> String {
    if template.chars().all(|c| !c.is_lowercase()) && template.len() > 1 {
        word.to_uppercase()
    } else if template.chars().next().is_some_and(char::is_uppercase) {
        let mut c = word.chars();
        c.next().map_or(String::new(), |f| f.to_uppercase().collect::<String>() + c.as_str())
    } else {
        word.to_string()
    }
}

/// Flips the spatial terms of `text`.
pub fn flip(text: &str) -> String {
    // Pass 1: each word that has an antonym becomes a placeholder holding its antonym.
    let mut marked: Vec<(bool, String)> = Vec::new();
    let mut word = String::new();
    let flush = |word: &mut String, out: &mut Vec<(bool, String)>| {
        if word.is_empty() {
            return;
        }
        match antonym(&word.to_lowercase()) {
            Some(a) => out.push((true, with_case_of(word, a))),
            None => out.push((false, word.clone())),
        }
        word.clear();
    };
    for ch in text.chars() {
        if ch.is_alphanumeric() {
            word.push(ch);
        } else {
            flush(&mut word, &mut marked);
            marked.push((false, ch.to_string()));
        }
    }
    flush(&mut word, &mut marked);
    // Pass 2: the placeholders turn into their antonyms; nothing is looked at twice.
    marked.into_iter().map(|(_, s)| s).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn antonyms_swap_once_inside_compounds_with_case_kept() {
        assert_eq!(
            flip("The rack (top-left) is left of the Front door."),
            "The rack (bottom-right) is right of the Back door."
        );
        assert_eq!(flip("open the drawer, then close it"), "close the drawer, then open it");
        assert_eq!(flip("LEFT"), "RIGHT");
        // Whole words only; phrasal verbs untouched.
        assert_eq!(flip("pick up the leftover topping, backpack"), "pick up the leftover topping, backpack");
        assert_eq!(flip(&flip("left right top")), "left right top");
    }
}
