//! Corruption policies: pure, deterministic functions of (tokens or text, seed, episode, step).
//! One module per policy; token-level policies work on ids, text-level ones detokenize, transform
//! and retokenize, keeping the `<think>` ... `</think>` wrapping.

mod entity_swap;
mod passthrough;

use crate::spec::{PolicySpec, SpecError};
use ipc_schema::vocab::{Vocab, VocabError};

pub use entity_swap::EntitySwap;
pub use passthrough::Passthrough;

/// Where in the run a message is: a policy's randomness is a function of these and its seed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Context {
    pub episode_id: u64,
    pub step: u32,
}

/// Errors of applying a policy.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Vocab(#[from] VocabError),
}

/// A corruption policy.
pub trait Policy: Send {
    /// The spec it was built from.
    fn spec(&self) -> &PolicySpec;
    /// The corrupted token ids of `ids`.
    fn apply(&self, ids: &[u32], ctx: Context, vocab: &Vocab) -> Result<Vec<u32>, PolicyError>;
}

/// The policies this build knows, with a line each (`cotbus policy list`).
pub const KNOWN_POLICIES: &[(&str, &str)] = &[
    ("passthrough", "forward unchanged"),
    ("entity_swap", "replace every object mention by another LIBERO object (param: seed)"),
];

/// Builds the policy a spec names; unknown names and bad parameters are refused.
pub fn build_policy(spec: &PolicySpec) -> Result<Box<dyn Policy>, SpecError> {
    let no_params = |spec: &PolicySpec| match spec.params.keys().next() {
        Some(k) => {
            Err(SpecError::BadParameter { policy: spec.name.clone(), problem: format!("takes no parameter {k:?}") })
        }
        None => Ok(()),
    };
    match spec.name.as_str() {
        "passthrough" => {
            no_params(spec)?;
            Ok(Box::new(Passthrough::new(spec.clone())))
        }
        "entity_swap" => {
            no_params(spec)?;
            Ok(Box::new(EntitySwap::new(spec.clone())))
        }
        other => Err(SpecError::UnknownPolicy {
            name: other.to_string(),
            known: KNOWN_POLICIES.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", "),
        }),
    }
}

/// Applies a text transform to the CoT inside `ids`, keeping everything outside the
/// `<think>`...`</think>` span (and the tags) as it was.
pub fn map_cot_text(ids: &[u32], vocab: &Vocab, f: impl FnOnce(&str) -> String) -> Result<Vec<u32>, VocabError> {
    let sp = vocab.special();
    let start = ids.iter().position(|&i| i == sp.think).map_or(0, |p| p + 1);
    let end = ids[start..].iter().position(|&i| i == sp.think_end).map_or(ids.len(), |p| start + p);
    let text = vocab.decode(&ids[start..end])?;
    let mut out = ids[..start].to_vec();
    out.extend(vocab.encode(&f(&text))?);
    out.extend_from_slice(&ids[end..]);
    Ok(out)
}

/// A 64-bit seed for one message's randomness, from the policy seed and the message's place.
pub fn message_seed(seed: u64, ctx: Context) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in seed.to_le_bytes().into_iter().chain(ctx.episode_id.to_le_bytes()).chain(ctx.step.to_le_bytes()) {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

#[cfg(test)]
pub(crate) mod test_vocab {
    use ipc_schema::vocab::Vocab;

    /// A small vocabulary trained in memory (tests never read the shipped file).
    pub fn vocab() -> Vocab {
        let corpus = [
            "The ketchup (left) is on the table. The target basket (back-right) is accessible.",
            "Other objects include a milk (left), a black bowl (front). The immediate goal is to acquire the ketchup.",
            "pick up the alphabet soup and place it in the basket",
        ];
        Vocab::train(corpus.iter().cycle().take(30), 400).unwrap()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_policies_and_parameters_are_refused_with_the_known_list() {
        let e = build_policy(&PolicySpec::named("pirate")).err().unwrap().to_string();
        assert!(e.contains("pirate") && e.contains("entity_swap"), "{e}");
        let e = build_policy(&PolicySpec::parse("passthrough:fraction=0.5").unwrap()).err().unwrap().to_string();
        assert!(e.contains("fraction"), "{e}");
        assert!(build_policy(&PolicySpec::parse("entity_swap:seed=3").unwrap()).is_ok());
    }

    #[test]
    fn text_mapping_keeps_the_think_tags_and_whatever_lies_outside() {
        let v = test_vocab::vocab();
        let sp = v.special();
        let mut ids = vec![sp.action];
        ids.extend(v.encode_cot("The milk (left) is on the table.").unwrap());
        ids.push(sp.action);
        let out = map_cot_text(&ids, &v, |t| t.replace("milk", "ketchup")).unwrap();
        assert_eq!(out[0], sp.action);
        assert_eq!(out[1], sp.think);
        assert_eq!(out[out.len() - 2], sp.think_end);
        assert_eq!(v.decode_cot(&out).unwrap(), "The ketchup (left) is on the table.");
    }
}
