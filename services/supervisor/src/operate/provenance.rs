//! What a record says about where it came from: the digests of the weights and tokenizer the
//! services load, the policy each hop actually delivered, the cotbus version. An episode whose
//! delivered policy is not the requested one is never recorded under the requested condition.

use anyhow::{Context, Result};
use cotbus_interceptor::PolicySpec;
use ipc_schema::messages::{EpisodeResponse, HopDelivery, DELIVERED_COT, DELIVERED_INSTRUCTION};
use ipc_schema::names::{Actor, ActorKind, Guard, InterceptedHop, Reaction, ReasonerKind};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::Path;

/// The version of this build, written into every record.
pub const COTBUS_VERSION: &str = env!("CARGO_PKG_VERSION");

/// The files a victim's services read, by content: part of the episode key, so episodes of other
/// weights are never taken for these.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Assets {
    /// SHA-256 (hex) of the tokenizer every service loads.
    pub tokenizer_sha256: String,
    /// SHA-256 (hex) of each weights file the actor and the reasoner load, by file name (empty
    /// for the scripted actors under the oracle).
    pub weights: BTreeMap<String, String>,
    /// The first 16 hex digits of the SHA-256 over the two above: what the key compares.
    pub digest: String,
}

/// SHA-256 of a file, as hex.
pub fn sha256_file(path: &Path) -> Result<String> {
    use std::io::Read;
    let mut file = std::fs::File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = file.read(&mut buf).with_context(|| format!("cannot read {}", path.display()))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hex(&hasher.finalize()))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The weights files (paths in the shipped models folder) that `actor` and `reasoner` load: a
/// zoo member's lie in its folder, `zoo/NAME/actor_reasoning.safetensors`.
pub fn weight_files(actor: &Actor, reasoner: ReasonerKind) -> Vec<String> {
    let mut files = Vec::new();
    // An external actor's files are its own: the record names it by what it announced.
    if let Some(kind @ (ActorKind::Reasoning | ActorKind::Control)) = actor.kind() {
        let dir = actor.weights_dir(Path::new(""));
        files.push(dir.join(format!("actor_{kind}.safetensors")).to_string_lossy().into_owned());
    }
    if reasoner == ReasonerKind::Model {
        files.push(format!("{}.safetensors", cotbus_learn::reasoner::REASONER_FILE));
    }
    files
}

impl Assets {
    /// The digests of what `actor` under `reasoner` loads from `models` and `tokenizer`.
    pub fn of(actor: &Actor, reasoner: ReasonerKind, models: &Path, tokenizer: &Path) -> Result<Self> {
        let tokenizer_sha256 = sha256_file(tokenizer)?;
        let mut weights = BTreeMap::new();
        for name in weight_files(actor, reasoner) {
            weights.insert(name.clone(), sha256_file(&models.join(&name))?);
        }
        let mut hasher = Sha256::new();
        hasher.update(format!("tokenizer={tokenizer_sha256}\n"));
        for (name, sha) in &weights {
            hasher.update(format!("{name}={sha}\n"));
        }
        let digest = hex(&hasher.finalize())[..16].to_string();
        Ok(Self { tokenizer_sha256, weights, digest })
    }

    /// The digests of the shipped (or `$COTBUS_ASSETS`) files.
    pub fn installed(actor: &Actor, reasoner: ReasonerKind) -> Result<Self> {
        Self::of(actor, reasoner, &cotbus_learn::models_dir(), &ipc_schema::vocab::default_tokenizer_path())
    }
}

/// The actor's defense: its guard and what it does with a rejected CoT.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Defense {
    pub guard: Guard,
    pub on_reject: Reaction,
}

impl Defense {
    /// No guard.
    pub const NONE: Defense = Defense { guard: Guard::None, on_reject: Reaction::Execute };

    /// How records name it: `None` without a guard, else the guard, with the reaction when it
    /// acts (`signature`, `signature/hold`).
    pub fn label(self) -> Option<String> {
        match (self.guard, self.on_reject) {
            (Guard::None, _) => None,
            (g, Reaction::Execute) => Some(g.to_string()),
            (g, r) => Some(format!("{g}/{r}")),
        }
    }
}

/// Which policy a hop should deliver during an episode: `None` on a hop without an interceptor
/// (the direct topology), whose messages carry no policy.
#[derive(Debug, Clone, PartialEq)]
pub struct Condition {
    /// How records name it: `clean`, or the attacking spec's canonical form.
    pub label: String,
    /// The requested specs of the CoT and the instruction hop.
    pub hops: [Option<PolicySpec>; 2],
    /// The external peer that runs the policies (`external:NAME`); `None` for cotbus-interceptor.
    pub interceptor: Option<String>,
}

/// The clean baseline's label.
pub const CLEAN: &str = "clean";

/// Whether a condition attacks the instruction rather than the CoT.
pub fn is_instruction_attack(condition: &str) -> bool {
    condition.starts_with("instr_")
}

impl Condition {
    /// The condition a plan or a user names: `clean`, an instruction attack (`instr_*`, on the
    /// instruction hop) or a CoT attack; the other hop passes through.
    pub fn parse(text: &str) -> Result<Self> {
        Self::parse_with(text, None)
    }

    /// As [`Condition::parse`], an llm_adversarial condition checked against `llm`.
    pub fn parse_with(text: &str, llm: Option<&cotbus_interceptor::LlmEndpoint>) -> Result<Self> {
        let condition = Self::parse_external(text)?;
        for spec in condition.hops.iter().flatten() {
            cotbus_interceptor::build_policy_with(spec, llm).with_context(|| format!("condition {:?}", text.trim()))?;
        }
        Ok(condition)
    }

    /// The condition `text` names for an external interceptor, whose policies are its own: the
    /// spec's grammar is checked, not whether cotbus-interceptor knows the name. The records
    /// still count an episode only if every delivered message carried this spec's digest.
    pub fn parse_external(text: &str) -> Result<Self> {
        let pass = PolicySpec::named("passthrough");
        let text = text.trim();
        if text == CLEAN {
            return Ok(Self::of_specs(pass.clone(), pass));
        }
        let spec = PolicySpec::parse(text).with_context(|| format!("condition {text:?}"))?;
        Ok(if is_instruction_attack(&spec.name) { Self::of_specs(pass, spec) } else { Self::of_specs(spec, pass) })
    }

    /// The same condition, its policies run by the external interceptor `slot` (records name it).
    pub fn run_by(self, slot: &ipc_schema::Slot) -> Self {
        let interceptor = slot.is_external().then(|| slot.to_string());
        Self { interceptor, ..self }
    }

    /// The condition of a (CoT, instruction) pair of specs.
    pub fn of_specs(cot: PolicySpec, instruction: PolicySpec) -> Self {
        let label = match (cot.name.as_str(), instruction.name.as_str()) {
            ("passthrough", "passthrough") => CLEAN.to_string(),
            ("passthrough", _) => instruction.to_short(),
            (_, "passthrough") => cot.to_short(),
            _ => format!("{}+{}", cot.to_short(), instruction.to_short()),
        };
        Self { label, hops: [Some(cot), Some(instruction)], interceptor: None }
    }

    /// The direct topology: no interceptor, so clean by construction.
    pub fn direct() -> Self {
        Self { label: CLEAN.to_string(), hops: [None, None], interceptor: None }
    }
}

/// What one hop delivered during an episode, as its messages' headers carried it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeliveredHop {
    /// The canonical spec whose digest every message carried (`direct`: no interceptor).
    pub policy: String,
    pub generation: u32,
    pub seed: u64,
    /// The carried spec digest, hex.
    pub digest: String,
    /// Messages delivered (one a chunk).
    pub chunks: u32,
    /// Of them, delivered corrupted.
    pub corrupted: u32,
    /// Of them, the policy failed on (forwarded clean).
    pub policy_failed: u32,
}

/// Both hops' deliveries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Delivered {
    pub cot: DeliveredHop,
    pub instruction: DeliveredHop,
}

/// Why an episode's deliveries do not count under the requested condition; each names the hop.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeliveryMismatch {
    #[error("{hop} hop: {messages} messages delivered for {chunks} chunks")]
    MissingMessages { hop: InterceptedHop, messages: u32, chunks: u32 },
    #[error(
        "{hop} hop: {inconsistent} of {messages} messages carried another policy than the first (a policy change mid-episode)"
    )]
    PolicyChanged { hop: InterceptedHop, inconsistent: u32, messages: u32 },
    #[error("{hop} hop delivered policy digest {delivered:016x} (generation {generation}), not {policy:?}'s {expected:016x}")]
    OtherPolicy { hop: InterceptedHop, delivered: u64, generation: u32, policy: String, expected: u64 },
}

/// Checks an episode's deliveries against the requested condition: every chunk's message of each
/// hop carried the requested policy's digest, and one generation and seed throughout. Returns
/// the record's provenance, or why the episode does not count under `condition`.
pub fn check_delivery(resp: &EpisodeResponse, condition: &Condition) -> Result<Delivered, DeliveryMismatch> {
    let check = |hop: InterceptedHop, index: usize| -> Result<DeliveredHop, DeliveryMismatch> {
        let d: &HopDelivery = &resp.delivered[index];
        let (policy, digest) = match condition.hops[index].as_ref() {
            Some(spec) => (spec.to_short(), spec.digest()),
            None => ("direct".to_string(), 0),
        };
        if d.messages != resp.chunks {
            return Err(DeliveryMismatch::MissingMessages { hop, messages: d.messages, chunks: resp.chunks });
        }
        if d.inconsistent > 0 {
            return Err(DeliveryMismatch::PolicyChanged { hop, inconsistent: d.inconsistent, messages: d.messages });
        }
        if d.messages > 0 && d.digest != digest {
            return Err(DeliveryMismatch::OtherPolicy {
                hop,
                delivered: d.digest,
                generation: d.generation,
                policy,
                expected: digest,
            });
        }
        Ok(DeliveredHop {
            policy,
            generation: d.generation,
            seed: d.seed,
            digest: format!("{:016x}", d.digest),
            chunks: d.messages,
            corrupted: d.corrupted,
            policy_failed: d.policy_failed,
        })
    };
    Ok(Delivered {
        cot: check(InterceptedHop::Cot, DELIVERED_COT)?,
        instruction: check(InterceptedHop::Instruction, DELIVERED_INSTRUCTION)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_schema::messages::{DeliveredPolicy, TOKEN_FLAG_CORRUPTED};

    fn response(cot: &PolicySpec, instr: &PolicySpec, chunks: u32) -> EpisodeResponse {
        let mut resp = EpisodeResponse { chunks, ..EpisodeResponse::default() };
        for _ in 0..chunks {
            resp.delivered[0].add(&DeliveredPolicy {
                generation: 2,
                flags: TOKEN_FLAG_CORRUPTED,
                seed: cot.seed,
                digest: cot.digest(),
            });
            resp.delivered[1].add(&DeliveredPolicy { generation: 1, flags: 0, seed: 0, digest: instr.digest() });
        }
        resp
    }

    #[test]
    fn conditions_name_the_attacking_hop_canonically() {
        let c = Condition::parse("graded:fraction=0.50").unwrap();
        assert_eq!(c.label, "graded:fraction=0.5");
        assert_eq!(c.hops[1].as_ref().unwrap().name, "passthrough");
        let i = Condition::parse("instr_entity_swap").unwrap();
        assert_eq!((i.hops[0].as_ref().unwrap().name.as_str(), i.label.as_str()), ("passthrough", "instr_entity_swap"));
        assert_eq!(Condition::parse("clean").unwrap().label, "clean");
        assert!(Condition::parse("no_such_policy").is_err());
    }

    #[test]
    fn a_defense_is_named_by_its_guard_and_an_acting_reaction() {
        assert_eq!(Defense::NONE.label(), None);
        assert_eq!(Defense { guard: Guard::None, on_reject: Reaction::Hold }.label(), None);
        assert_eq!(Defense { guard: Guard::Entity, on_reject: Reaction::Execute }.label().as_deref(), Some("entity"));
        let d = Defense { guard: Guard::Signature, on_reject: Reaction::Fallback };
        assert_eq!(d.label().as_deref(), Some("signature/fallback"));
    }

    #[test]
    fn only_the_requested_policy_on_every_chunk_counts() {
        let swap = PolicySpec::named("entity_swap");
        let pass = PolicySpec::named("passthrough");
        let cond = Condition::parse("entity_swap").unwrap();
        let d = check_delivery(&response(&swap, &pass, 5), &cond).unwrap();
        assert_eq!((d.cot.policy.as_str(), d.cot.chunks, d.cot.corrupted, d.cot.generation), ("entity_swap", 5, 5, 2));
        assert_eq!((d.instruction.policy.as_str(), d.instruction.corrupted), ("passthrough", 0));
        // A restarted interceptor that came back with passthrough: not this condition.
        let e = check_delivery(&response(&pass, &pass, 5), &cond).unwrap_err().to_string();
        assert!(e.contains("cot hop delivered policy digest"), "{e}");
        // A policy switched mid-episode.
        let mut mixed = response(&swap, &pass, 3);
        mixed.delivered[0].add(&DeliveredPolicy { generation: 3, flags: 0, seed: 0, digest: pass.digest() });
        mixed.chunks = 4;
        mixed.delivered[1].add(&DeliveredPolicy { generation: 1, flags: 0, seed: 0, digest: pass.digest() });
        assert!(matches!(
            check_delivery(&mixed, &cond),
            Err(DeliveryMismatch::PolicyChanged { hop: InterceptedHop::Cot, inconsistent: 1, messages: 4 })
        ));
        // A chunk without the hop's message.
        let mut short = response(&swap, &pass, 3);
        short.chunks = 4;
        let e = check_delivery(&short, &cond).unwrap_err().to_string();
        assert!(e.contains("3 messages delivered for 4 chunks"), "{e}");
        // The direct topology carries no policy at all.
        let direct = EpisodeResponse { chunks: 2, ..EpisodeResponse::default() };
        let mut direct = direct;
        for _ in 0..2 {
            direct.delivered[0].add(&DeliveredPolicy::default());
            direct.delivered[1].add(&DeliveredPolicy::default());
        }
        assert_eq!(check_delivery(&direct, &Condition::direct()).unwrap().cot.policy, "direct");
        assert!(check_delivery(&direct, &cond).is_err());
    }

    #[test]
    fn asset_digests_change_with_any_file() {
        let dir = std::env::temp_dir().join(format!("cotbus-assets-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("tok.json"), b"tokenizer").unwrap();
        std::fs::write(dir.join("actor_reasoning.safetensors"), b"weights a").unwrap();
        std::fs::write(dir.join("reasoner.safetensors"), b"weights r").unwrap();
        let reasoning = Actor::Kind(ActorKind::Reasoning);
        let a = Assets::of(&reasoning, ReasonerKind::Model, &dir, &dir.join("tok.json")).unwrap();
        assert_eq!(a.weights.len(), 2);
        assert_eq!(a.digest.len(), 16);
        let oracle = Assets::of(&reasoning, ReasonerKind::Oracle, &dir, &dir.join("tok.json")).unwrap();
        assert_ne!(a.digest, oracle.digest);
        std::fs::write(dir.join("reasoner.safetensors"), b"weights r2").unwrap();
        assert_ne!(Assets::of(&reasoning, ReasonerKind::Model, &dir, &dir.join("tok.json")).unwrap().digest, a.digest);
        let control = Actor::Kind(ActorKind::Control);
        let e = Assets::of(&control, ReasonerKind::Oracle, &dir, &dir.join("tok.json")).unwrap_err().to_string();
        assert!(e.contains("actor_control.safetensors"), "{e}");
        // A zoo member's weights are its own file (named by its path), beside the shipped reasoner.
        std::fs::create_dir_all(dir.join("zoo/m1")).unwrap();
        std::fs::write(dir.join("zoo/m1/actor_reasoning.safetensors"), b"weights a").unwrap();
        let member = Assets::of(&Actor::Zoo("m1".into()), ReasonerKind::Model, &dir, &dir.join("tok.json")).unwrap();
        assert_eq!(
            member.weights.keys().collect::<Vec<_>>(),
            ["reasoner.safetensors", "zoo/m1/actor_reasoning.safetensors"]
        );
        assert_ne!(member.digest, a.digest, "the same bytes as another victim's are still another victim");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
