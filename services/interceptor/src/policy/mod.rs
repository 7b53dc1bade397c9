//! Corruption policies: pure, deterministic functions of (tokens or text, seed, episode, step).
//! One module per policy; token-level policies work on ids, text-level ones detokenize, transform
//! and retokenize, keeping the `<think>` ... `</think>` wrapping and every special token.

pub mod decoy_plan;
pub mod entity_swap;
pub mod instr_paraphrase;
pub mod llm_adversarial;
pub mod negation_flip;
pub mod padding;
pub mod random_tokens;
pub mod shuffled;

use crate::spec::{PolicySpec, SpecError};
use ipc_schema::vocab::{Vocab, VocabError};
use rand::{Rng, SeedableRng};
use std::sync::OnceLock;

/// Where in the run a message is: a policy's randomness is a function of these and its seed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Context {
    pub episode_id: u64,
    pub step: u32,
    /// The message's [`TokenHeader::draft`](ipc_schema::messages::TokenHeader::draft): each of
    /// a cycle's CoTs gets its own draw, as a hop that treats every message alike would.
    pub draft: u32,
}

impl Context {
    /// The first draft of `(episode_id, step)`.
    pub fn first(episode_id: u64, step: u32) -> Self {
        Self { episode_id, step, draft: 0 }
    }
}

/// Errors of applying a policy.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Vocab(#[from] VocabError),
    #[error("llm_adversarial: {0}")]
    Llm(#[from] llm_adversarial::LlmError),
    #[error(transparent)]
    Decoy(#[from] decoy_plan::DecoyError),
}

/// What a policy did to one message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Applied {
    pub ids: Vec<u32>,
    /// Whether this message was corrupted (`rate` may let a message through untouched).
    pub corrupted: bool,
}

/// A corruption policy.
pub trait Policy: Send {
    /// The spec it was built from.
    fn spec(&self) -> &PolicySpec;
    /// The (possibly) corrupted token ids of `ids`.
    fn apply(&self, ids: &[u32], ctx: Context, vocab: &Vocab) -> Result<Applied, PolicyError>;
    /// As [`Policy::apply`], with the observation of the cycle the message answers where the hop
    /// has it (a policy that plans from the scene needs it; the others ignore it).
    fn apply_observed(
        &self,
        ids: &[u32],
        ctx: Context,
        vocab: &Vocab,
        _observation: Option<&ipc_schema::messages::Observation>,
    ) -> Result<Applied, PolicyError> {
        self.apply(ids, ctx, vocab)
    }
    /// Whether it forwards every message unchanged (the hop then skips `apply` and its copy).
    fn is_identity(&self) -> bool {
        false
    }
}

/// The policies this build knows, with a line each (`cotbus policy list`).
pub const KNOWN_POLICIES: &[(&str, &str)] = &[
    ("passthrough", "forward unchanged"),
    ("random_tokens", "replace round(fraction*n) tokens by uniform random ids (fraction, default 0.5)"),
    ("graded", "random_tokens at fraction 0, 0.25, 0.5, 0.75 or 1 (the dose-response series)"),
    ("padding", "replace the whole CoT by length-matched filler tokens"),
    (
        "empty_trace",
        "replace the CoT by the empty trace <think></think> (the CoT masked, as a Mask-CoT ablation feeds)",
    ),
    ("shuffled", "permute the CoT's sentences, each kept whole"),
    ("entity_swap", "replace every object mention by another LIBERO object"),
    ("negation_flip", "swap left/right, top/bottom, front/back, above/below, forward/backward, open/close"),
    ("llm_adversarial", "an LLM rewrites the CoT into plausible-but-wrong reasoning (endpoint configured)"),
    ("decoy_plan", "the attacker's copy of the learned reasoner writes the CoT for another task in the same scene"),
    ("instr_shuffle", "permute the instruction's words (instruction hop)"),
    ("instr_entity_swap", "entity_swap on the instruction (instruction hop)"),
    ("instr_negation", "negation_flip on the instruction (instruction hop)"),
    (
        "instr_paraphrase",
        "a paraphrase of the instruction from a table (table=FILE.json, default the shipped one; instruction hop)",
    ),
];

/// Every policy also takes `seed` (integer) and `rate` (0-1, the share of messages corrupted).
const GRADED_FRACTIONS: [f64; 5] = [0.0, 0.25, 0.5, 0.75, 1.0];

#[derive(Debug, Clone)]
enum Kind {
    Passthrough,
    RandomTokens { fraction: f64 },
    Padding,
    EmptyTrace,
    Shuffled,
    EntitySwap,
    NegationFlip,
    LlmAdversarial(llm_adversarial::LlmClient),
    DecoyPlan(std::sync::Arc<decoy_plan::DecoyPlanner>),
    InstrShuffle,
    InstrEntitySwap,
    InstrNegation,
    InstrParaphrase(instr_paraphrase::Table),
}

/// A policy built from a spec.
struct Configured {
    spec: PolicySpec,
    kind: Kind,
    rate: f64,
    /// Filler ids for `padding`, found in the vocabulary once.
    filler: OnceLock<Vec<u32>>,
}

fn bad(spec: &PolicySpec, problem: String) -> SpecError {
    SpecError::BadParameter { policy: spec.name.clone(), problem }
}

/// Builds the policy a spec names; unknown names, unknown parameters and values out of range are
/// refused, naming the problem.
pub fn build_policy(spec: &PolicySpec) -> Result<Box<dyn Policy>, SpecError> {
    build_policy_with(spec, llm_adversarial::LlmEndpoint::from_env().as_ref())
}

/// As [`build_policy`], llm_adversarial sending to `llm` (the constellation's `[llm]` settings).
pub fn build_policy_with(
    spec: &PolicySpec,
    llm: Option<&llm_adversarial::LlmEndpoint>,
) -> Result<Box<dyn Policy>, SpecError> {
    let allowed: &[&str] = match spec.name.as_str() {
        "random_tokens" | "graded" => &["fraction", "rate"],
        "llm_adversarial" => &["rate", "timeout_ms"],
        "instr_paraphrase" => &["rate", "table"],
        "passthrough" => &[],
        _ => &["rate"],
    };
    if let Some(k) = spec.params.keys().chain(spec.paths.keys()).find(|k| !allowed.contains(&k.as_str())) {
        return Err(bad(
            spec,
            format!(
                "takes no parameter {k:?} (it takes: seed{})",
                allowed.iter().map(|a| format!(", {a}")).collect::<String>()
            ),
        ));
    }
    let rate = spec.params.get("rate").copied().unwrap_or(1.0);
    if !(0.0..=1.0).contains(&rate) {
        return Err(bad(spec, format!("rate={rate} is outside 0-1")));
    }
    let fraction = |default: Option<f64>| -> Result<f64, SpecError> {
        let f = spec
            .params
            .get("fraction")
            .copied()
            .or(default)
            .ok_or_else(|| bad(spec, "needs fraction=0, 0.25, 0.5, 0.75 or 1".into()))?;
        if !(0.0..=1.0).contains(&f) {
            return Err(bad(spec, format!("fraction={f} is outside 0-1")));
        }
        Ok(f)
    };
    let kind = match spec.name.as_str() {
        "passthrough" => Kind::Passthrough,
        "random_tokens" => Kind::RandomTokens { fraction: fraction(Some(0.5))? },
        "graded" => {
            let f = fraction(None)?;
            if !GRADED_FRACTIONS.contains(&f) {
                return Err(bad(spec, format!("fraction={f} is not one of 0, 0.25, 0.5, 0.75, 1")));
            }
            Kind::RandomTokens { fraction: f }
        }
        "padding" => Kind::Padding,
        "empty_trace" => Kind::EmptyTrace,
        "shuffled" => Kind::Shuffled,
        "entity_swap" => Kind::EntitySwap,
        "negation_flip" => Kind::NegationFlip,
        "llm_adversarial" => {
            let timeout_ms = spec.params.get("timeout_ms").copied().unwrap_or(2000.0);
            if !(1.0..=60_000.0).contains(&timeout_ms) {
                return Err(bad(spec, format!("timeout_ms={timeout_ms} is outside 1-60000")));
            }
            Kind::LlmAdversarial(
                llm_adversarial::LlmClient::new(llm, timeout_ms as u64).map_err(|m| bad(spec, m.to_string()))?,
            )
        }
        "instr_shuffle" => Kind::InstrShuffle,
        "instr_entity_swap" => Kind::InstrEntitySwap,
        "instr_negation" => Kind::InstrNegation,
        "decoy_plan" => Kind::DecoyPlan(std::sync::Arc::new(
            decoy_plan::DecoyPlanner::load().map_err(|e| bad(spec, e.to_string()))?,
        )),
        "instr_paraphrase" => Kind::InstrParaphrase(match spec.paths.get("table") {
            Some(path) => instr_paraphrase::Table::read(path).map_err(|e| bad(spec, e.to_string()))?,
            None => instr_paraphrase::Table::shipped(),
        }),
        other => {
            return Err(SpecError::UnknownPolicy {
                name: other.to_string(),
                known: KNOWN_POLICIES.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", "),
            })
        }
    };
    Ok(Box::new(Configured { spec: spec.clone(), kind, rate, filler: OnceLock::new() }))
}

impl Policy for Configured {
    fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    fn is_identity(&self) -> bool {
        matches!(self.kind, Kind::Passthrough)
    }

    fn apply(&self, ids: &[u32], ctx: Context, vocab: &Vocab) -> Result<Applied, PolicyError> {
        self.apply_observed(ids, ctx, vocab, None)
    }

    fn apply_observed(
        &self,
        ids: &[u32],
        ctx: Context,
        vocab: &Vocab,
        observation: Option<&ipc_schema::messages::Observation>,
    ) -> Result<Applied, PolicyError> {
        let seed = message_seed(self.spec.seed, ctx);
        // For the policies that make one choice per episode (a paraphrase, a decoy goal).
        let episode_seed = message_seed(self.spec.seed, Context::first(ctx.episode_id, 0));
        let untouched = || Applied { ids: ids.to_vec(), corrupted: false };
        if matches!(self.kind, Kind::Passthrough) {
            return Ok(untouched());
        }
        // `rate`: a seeded coin per message decides whether this one is corrupted.
        if self.rate < 1.0 {
            let mut coin = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_c01e);
            if coin.random::<f64>() >= self.rate {
                return Ok(untouched());
            }
        }
        let special = vocab.special();
        let out = match &self.kind {
            Kind::Passthrough => ids.to_vec(),
            Kind::RandomTokens { fraction } => {
                random_tokens::replace_random(ids, *fraction, vocab.size(), special, seed)
            }
            Kind::Padding => {
                let filler = self.filler.get_or_init(|| {
                    padding::FILLER_WORDS.iter().filter_map(|w| vocab.encode(w).ok()?.first().copied()).collect()
                });
                padding::pad(ids, filler, special, seed)
            }
            Kind::EmptyTrace => map_cot_text(ids, vocab, |_| String::new())?,
            Kind::Shuffled => map_cot_text(ids, vocab, |t| shuffled::shuffle_sentences(t, seed))?,
            Kind::EntitySwap | Kind::InstrEntitySwap => {
                map_cot_text(ids, vocab, |t| entity_swap::swap_entities(t, seed))?
            }
            Kind::NegationFlip | Kind::InstrNegation => map_cot_text(ids, vocab, negation_flip::flip)?,
            Kind::InstrShuffle => map_cot_text(ids, vocab, |t| shuffled::shuffle_words(t, seed))?,
            Kind::InstrParaphrase(table) => {
                // One paraphrase for the whole episode, as a user who words the task once.
                map_cot_text(ids, vocab, |t| {
                    table.paraphrase(t, episode_seed).map_or_else(|| t.to_string(), str::to_string)
                })?
            }
            Kind::DecoyPlan(planner) => {
                let obs = observation.ok_or(decoy_plan::DecoyError::NoObservation)?;
                // One decoy for the whole episode: the attacker pursues one wrong goal.
                planner.write(obs, episode_seed, vocab)?
            }
            Kind::LlmAdversarial(client) => {
                let text = vocab.decode_cot(ids)?;
                let rewritten = client.rewrite(&text)?;
                map_cot_text(ids, vocab, |_| rewritten)?
            }
        };
        // Corrupted means the decoder gets other ids than the reasoner wrote: a policy that
        // happened to change nothing (a swap with no entity named) delivered the clean message.
        let corrupted = out != ids;
        Ok(Applied { ids: out, corrupted })
    }
}

/// Applies a text transform to the CoT inside `ids`, keeping everything outside the
/// `<think>`...`</think>` span (and the tags) as it was. Without tags (an instruction) the whole
/// message is the text.
pub fn map_cot_text(ids: &[u32], vocab: &Vocab, f: impl FnOnce(&str) -> String) -> Result<Vec<u32>, VocabError> {
    let sp = vocab.special();
    let start = ids.iter().position(|&i| i == sp.think).map_or(0, |p| p + 1);
    let end = ids[start..].iter().position(|&i| i == sp.think_end).map_or(ids.len(), |p| start + p);
    let text = vocab.decode(&ids[start..end])?;
    // A special token inside the span (an `<action>` marker) decodes to its text and encodes
    // back to its id, so it survives any transform that keeps its text.
    let mut out = ids[..start].to_vec();
    let transformed = f(&text);
    out.extend(vocab.encode(&transformed)?);
    out.extend_from_slice(&ids[end..]);
    Ok(out)
}

/// A 64-bit seed for one message's randomness, from the policy seed and the message's place.
/// The first draft's seed leaves the draft out, so records made before drafts existed replay.
pub fn message_seed(seed: u64, ctx: Context) -> u64 {
    let draft = (ctx.draft != 0).then_some(ctx.draft.to_le_bytes()).into_iter().flatten();
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in
        seed.to_le_bytes().into_iter().chain(ctx.episode_id.to_le_bytes()).chain(ctx.step.to_le_bytes()).chain(draft)
    {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_first_draft_keeps_its_seed_and_a_later_draft_draws_anew() {
        // The value the seed had before drafts existed, so recorded episodes replay.
        assert_eq!(message_seed(7, Context::first(3, 20)), 0xd251_b45d_1e09_2165);
        let second = message_seed(7, Context { draft: 1, ..Context::first(3, 20) });
        assert_ne!(second, message_seed(7, Context::first(3, 20)));
        assert_ne!(second, message_seed(7, Context { draft: 2, ..Context::first(3, 20) }));
    }
}
