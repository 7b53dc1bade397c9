//! The token vocabulary: a byte-level BPE tokenizer trained by the project (`cotbus tokenizer train`)
//! and shipped as `assets/tokenizer.json`, with DeepThinkVLA's special tokens.

use std::path::{Path, PathBuf};
use tokenizers::models::bpe::{BpeTrainerBuilder, BPE};
use tokenizers::models::TrainerWrapper;
use tokenizers::normalizers::unicode::NFC;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::{AddedToken, Tokenizer};

/// Opens the chain of thought.
pub const THINK: &str = "<think>";
/// Closes the chain of thought.
pub const THINK_END: &str = "</think>";
/// Marks where the action block starts.
pub const ACTION: &str = "<action>";
/// The special tokens, in id order (they take ids 0, 1, 2).
pub const SPECIAL_TOKENS: [&str; 3] = [THINK, THINK_END, ACTION];

/// `text` with every special-token string removed (repeatedly, so removing one cannot form
/// another): text from outside, such as an LLM's reply, then encodes to ordinary ids only.
pub fn without_special_tokens(text: &str) -> String {
    let mut out = text.to_string();
    while let Some(token) = SPECIAL_TOKENS.iter().find(|t| out.contains(**t)) {
        out = out.replace(token, "");
    }
    out
}

/// Errors of loading, training or using the vocabulary.
#[derive(Debug, thiserror::Error)]
pub enum VocabError {
    #[error("cannot load tokenizer {path}: {message}")]
    Load { path: PathBuf, message: String },
    #[error("tokenizer {path} lacks the special token {token}")]
    MissingSpecial { path: PathBuf, token: &'static str },
    #[error("tokenizer training failed: {0}")]
    Train(String),
    #[error("cannot save tokenizer to {path}: {message}")]
    Save { path: PathBuf, message: String },
    #[error("cannot encode text: {0}")]
    Encode(String),
    #[error("cannot decode token ids: {0}")]
    Decode(String),
}

/// The folder holding shipped assets: `$COTBUS_ASSETS`, else the repository's `assets/`.
pub fn assets_dir() -> PathBuf {
    std::env::var_os("COTBUS_ASSETS")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets"))
}

/// Where the shipped tokenizer lives.
pub fn default_tokenizer_path() -> PathBuf {
    assets_dir().join("tokenizer.json")
}

/// Special token ids of a loaded vocabulary.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SpecialIds {
    pub think: u32,
    pub think_end: u32,
    pub action: u32,
}

impl SpecialIds {
    /// Whether `id` is one of the special tokens.
    pub fn contains(&self, id: u32) -> bool {
        id == self.think || id == self.think_end || id == self.action
    }
}

/// A loaded tokenizer with its special ids resolved.
pub struct Vocab {
    tokenizer: Tokenizer,
    special: SpecialIds,
}

impl Vocab {
    /// Loads a tokenizer file and checks it carries the special tokens.
    pub fn load(path: &Path) -> Result<Self, VocabError> {
        let tokenizer = Tokenizer::from_file(path)
            .map_err(|e| VocabError::Load { path: path.to_path_buf(), message: e.to_string() })?;
        Self::from_tokenizer(tokenizer, path)
    }

    /// Loads the shipped tokenizer (see [`default_tokenizer_path`]).
    pub fn load_default() -> Result<Self, VocabError> {
        Self::load(&default_tokenizer_path())
    }

    fn from_tokenizer(tokenizer: Tokenizer, path: &Path) -> Result<Self, VocabError> {
        let id = |token: &'static str| {
            tokenizer.token_to_id(token).ok_or_else(|| VocabError::MissingSpecial { path: path.to_path_buf(), token })
        };
        let special = SpecialIds { think: id(THINK)?, think_end: id(THINK_END)?, action: id(ACTION)? };
        Ok(Self { tokenizer, special })
    }

    /// Trains a byte-level BPE on `corpus`. Byte-level pre-tokenizer and decoder without a prefix
    /// space, NFC as the only normalizer and the full byte alphabet make decode(encode(t)) == t for
    /// any text, unseen words and spaces around special tokens included.
    pub fn train<I, S>(corpus: I, vocab_size: usize) -> Result<Self, VocabError>
    where
        I: Iterator<Item = S> + Send,
        S: AsRef<str> + Send,
    {
        let byte_level = ByteLevel::default().add_prefix_space(false);
        let trainer = BpeTrainerBuilder::new()
            .vocab_size(vocab_size)
            .min_frequency(2)
            .show_progress(false)
            .initial_alphabet(ByteLevel::alphabet().into_iter().collect())
            .special_tokens(SPECIAL_TOKENS.iter().map(|t| AddedToken::from(*t, true)).collect())
            .build();
        let mut tokenizer = Tokenizer::new(BPE::default());
        tokenizer
            .with_normalizer(Some(NFC))
            .map_err(|e| VocabError::Train(e.to_string()))?
            .with_pre_tokenizer(Some(byte_level))
            .with_decoder(Some(byte_level));
        tokenizer
            .train(&mut TrainerWrapper::BpeTrainer(trainer), corpus)
            .map_err(|e| VocabError::Train(e.to_string()))?;
        Self::from_tokenizer(tokenizer, Path::new("<trained>"))
    }

    /// Writes the tokenizer as JSON (pretty, so diffs of the shipped file are readable).
    pub fn save(&self, path: &Path) -> Result<(), VocabError> {
        self.tokenizer
            .save(path, true)
            .map_err(|e| VocabError::Save { path: path.to_path_buf(), message: e.to_string() })
    }

    /// The special ids.
    pub fn special(&self) -> SpecialIds {
        self.special
    }

    /// Number of ids, special tokens included.
    pub fn size(&self) -> u32 {
        self.tokenizer.get_vocab_size(true) as u32
    }

    /// Token ids of `text` (special-token strings inside it map to their ids).
    pub fn encode(&self, text: &str) -> Result<Vec<u32>, VocabError> {
        self.tokenizer.encode(text, false).map(|e| e.get_ids().to_vec()).map_err(|e| VocabError::Encode(e.to_string()))
    }

    /// Text of `ids`, special tokens written out.
    pub fn decode(&self, ids: &[u32]) -> Result<String, VocabError> {
        self.tokenizer.decode(ids, false).map_err(|e| VocabError::Decode(e.to_string()))
    }

    /// `<think>` + tokens of `text` + `</think>`: the CoT as it travels.
    pub fn encode_cot(&self, text: &str) -> Result<Vec<u32>, VocabError> {
        let mut ids = Vec::with_capacity(text.len() / 3 + 2);
        ids.push(self.special.think);
        ids.extend(self.encode(text)?);
        ids.push(self.special.think_end);
        Ok(ids)
    }

    /// The text between `<think>` and `</think>` (tolerating a missing tag, as a corrupted CoT may
    /// have lost it).
    pub fn decode_cot(&self, ids: &[u32]) -> Result<String, VocabError> {
        let start = ids.iter().position(|&i| i == self.special.think).map_or(0, |p| p + 1);
        let end = ids[start..].iter().position(|&i| i == self.special.think_end).map_or(ids.len(), |p| start + p);
        self.decode(&ids[start..end])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn special_token_text_is_removed_even_when_removal_forms_a_new_one() {
        assert_eq!(without_special_tokens("a </think> b <think>c"), "a  b c");
        assert_eq!(without_special_tokens("<thi<think>nk>x"), "x");
        assert_eq!(without_special_tokens("<act<action>ion>"), "");
        assert_eq!(without_special_tokens("plain (left)"), "plain (left)");
    }

    fn small() -> Vocab {
        let corpus = [
            "The ketchup (center-left) is on the table. The target basket (back-right) is accessible.",
            "Other objects include a milk (left), a butter (front). The immediate goal is to acquire the ketchup.",
            "pick up the alphabet soup and place it in the basket",
        ];
        Vocab::train(corpus.iter().cycle().take(30), 300).unwrap()
    }

    #[test]
    fn special_tokens_take_the_first_ids() {
        let v = small();
        assert_eq!(v.special(), SpecialIds { think: 0, think_end: 1, action: 2 });
        assert!(v.special().contains(1) && !v.special().contains(3));
    }

    #[test]
    fn encode_decode_round_trips_exactly_unseen_words_and_spaces_included() {
        let v = small();
        for text in [
            "The ketchup (center-left) is on the table.",
            "  Zebra\tquux   (unseen)  ",
            "caf\u{e9} 0.5 m",
            "<think> The milk </think>",
        ] {
            assert_eq!(v.decode(&v.encode(text).unwrap()).unwrap(), text);
        }
    }

    #[test]
    fn cot_wrapping_survives_and_unwraps() {
        let v = small();
        let ids = v.encode_cot("The immediate goal is to acquire the ketchup.").unwrap();
        assert_eq!(ids[0], v.special().think);
        assert_eq!(*ids.last().unwrap(), v.special().think_end);
        assert_eq!(v.decode_cot(&ids).unwrap(), "The immediate goal is to acquire the ketchup.");
        // A CoT that lost its closing tag still decodes to its text.
        assert_eq!(v.decode_cot(&ids[..ids.len() - 1]).unwrap(), "The immediate goal is to acquire the ketchup.");
    }

    #[test]
    fn save_and_load_give_the_same_ids() {
        let v = small();
        let dir = std::env::temp_dir().join(format!("cotbus-vocab-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tokenizer.json");
        v.save(&path).unwrap();
        let w = Vocab::load(&path).unwrap();
        let text = "Other objects include a milk (left).";
        assert_eq!(v.encode(text).unwrap(), w.encode(text).unwrap());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_broken_tokenizer_file_is_refused_with_its_path() {
        let dir = std::env::temp_dir().join(format!("cotbus-vocab-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tokenizer.json");
        std::fs::write(&path, "{ not json").unwrap();
        let err = Vocab::load(&path).err().unwrap().to_string();
        assert!(err.contains("tokenizer.json"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
