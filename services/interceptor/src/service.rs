//! The interceptor's loop: `cot/raw` -> policy -> `cot/delivered`, `instruction/raw` -> policy ->
//! `instruction/delivered`, and `interceptor/control` to swap policies while it runs. One thread
//! serves all three in arrival order, so a policy change falls between two messages: none is lost
//! or reordered.

use crate::policy::llm_adversarial::LlmEndpoint;
use crate::policy::{build_policy_with, Context, Policy};
use crate::spec::PolicySpec;
use ipc_schema::bus::{self, topic, Bus, BusError, ConstellationId};
use ipc_schema::messages::{
    ControlOp, ControlRequest, ControlResponse, InterceptedHop, Observation, TokenHeader, CONTROL_TEXT_LEN,
    MAX_COT_TOKENS, MAX_INSTRUCTION_TOKENS, TOKEN_FLAG_CORRUPTED, TOKEN_FLAG_POLICY_FAILED,
};
use ipc_schema::rendezvous::Role;
use ipc_schema::sign::SigningKey;
use ipc_schema::vocab::{Vocab, VocabError};
use ipc_schema::{read_fixed_str, write_fixed_str, Hop, SCHEMA_VERSION};
use std::time::Duration;

/// Errors that stop the interceptor.
#[derive(Debug, thiserror::Error)]
pub enum InterceptorError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Vocab(#[from] VocabError),
    #[error("initial policy: {0}")]
    Spec(#[from] crate::spec::SpecError),
}

/// How the interceptor is set up.
#[derive(Debug, Clone)]
pub struct InterceptorConfig {
    pub id: ConstellationId,
    pub tokenizer: std::path::PathBuf,
    pub cot_policy: PolicySpec,
    pub instruction_policy: PolicySpec,
    /// Generations the two policies start at: 1 on a first start; after a restart the
    /// supervisor hands on the next ones, so a generation never goes back.
    pub cot_generation: u32,
    pub instruction_generation: u32,
    /// Where llm_adversarial sends its rewrites (`[llm]` in cotbus.toml).
    pub llm: Option<LlmEndpoint>,
    /// The constellation's control key: a `Set` without its tag is refused.
    pub control_key: Option<SigningKey>,
}

use ipc_schema::sign::realtime_ns;

/// Who may change a policy: with a key, only a request tagged with it and dated after the last
/// one taken (and after this interceptor started), so neither a process without the key nor a
/// replay of a recorded request can.
pub struct ControlGate {
    key: Option<SigningKey>,
    last_issued_ns: u64,
}

impl ControlGate {
    /// A gate that takes requests dated after `started_ns`.
    pub fn new(key: Option<SigningKey>, started_ns: u64) -> Self {
        Self { key, last_issued_ns: started_ns }
    }

    /// Whether to take `req`, or why not.
    fn admit(&mut self, req: &ControlRequest) -> Result<(), &'static str> {
        let Some(key) = &self.key else { return Ok(()) };
        if !key.verify_control(req) {
            return Err("unauthenticated control request refused: no valid tag of the constellation's control key");
        }
        if req.issued_ns <= self.last_issued_ns {
            return Err("control request refused: dated before the last one taken (a replay)");
        }
        self.last_issued_ns = req.issued_ns;
        Ok(())
    }
}

/// The policy of one hop and how many times it was replaced.
pub struct HopPolicy {
    policy: Box<dyn Policy>,
    generation: u32,
    /// [`PolicySpec::digest`] of the policy, carried by every message it forwards.
    digest: u64,
    /// Longest message the outgoing service takes; a longer policy output is a failure.
    max_tokens: usize,
    /// Messages the policy failed on (forwarded clean), since this policy was set.
    failures: u64,
}

impl HopPolicy {
    /// The policy `spec` at `generation`, for a hop whose messages hold at most `max_tokens`.
    pub fn new(spec: &PolicySpec, generation: u32, max_tokens: usize) -> Result<Self, crate::spec::SpecError> {
        Self::with_llm(spec, generation, max_tokens, None)
    }

    /// As [`HopPolicy::new`], llm_adversarial sending to `llm`.
    pub fn with_llm(
        spec: &PolicySpec,
        generation: u32,
        max_tokens: usize,
        llm: Option<&LlmEndpoint>,
    ) -> Result<Self, crate::spec::SpecError> {
        let policy = build_policy_with(spec, llm)?;
        Ok(Self { digest: policy.spec().digest(), policy, generation: generation.max(1), max_tokens, failures: 0 })
    }

    /// Replaces the policy; the generation goes on.
    fn replace(&mut self, policy: Box<dyn Policy>) {
        self.digest = policy.spec().digest();
        self.policy = policy;
        self.generation = self.generation.saturating_add(1);
        self.failures = 0;
    }

    /// The active spec, its generation and failures, as JSON.
    fn describe(&self) -> serde_json::Value {
        serde_json::json!({
            "spec": self.policy.spec().to_short(),
            "generation": self.generation,
            "failures": self.failures,
        })
    }
}

/// The active policies as JSON (what `cotbus policy get` prints). Canonical specs are at most
/// [`crate::spec::MAX_CANONICAL_SPEC_LEN`] bytes, so this always fits a control reply.
fn describe(cot: &HopPolicy, instr: &HopPolicy) -> String {
    serde_json::json!({"cot": cot.describe(), "instruction": instr.describe()}).to_string()
}

fn response(status: u32, generation: u32, message: &str) -> ControlResponse {
    let mut r = ControlResponse {
        schema_version: SCHEMA_VERSION,
        status,
        generation,
        _reserved: 0,
        message: [0; CONTROL_TEXT_LEN],
    };
    write_fixed_str(&mut r.message, message);
    r
}

/// Forwards one message of a hop through its policy. A policy that fails (an error, or an output
/// longer than the hop takes) forwards the clean message, flags it and logs why, so the pipeline
/// never stalls on the attack and the record sees the failure. The message is read in place
/// (`ids` may be the shared-memory payload) and an identity policy forwards it with one copy,
/// into the outgoing loan. `cotbus bench` relays with this same function.
pub fn forward(
    hop: &mut HopPolicy,
    vocab: &Vocab,
    header: TokenHeader,
    ids: &[u32],
    recv_hop: Hop,
    send_hop: Hop,
    out: &ipc_schema::bus::TokenOutbox,
) {
    forward_observed(hop, vocab, header, ids, recv_hop, send_hop, out, None);
}

/// As [`forward`], with the observation of the cycle the message answers (for a policy that
/// plans from the scene: decoy_plan).
#[allow(clippy::too_many_arguments)]
pub fn forward_observed(
    hop: &mut HopPolicy,
    vocab: &Vocab,
    mut header: TokenHeader,
    ids: &[u32],
    recv_hop: Hop,
    send_hop: Hop,
    out: &ipc_schema::bus::TokenOutbox,
    observation: Option<&Observation>,
) {
    header.stamp.mark_recv(recv_hop);
    // Seeded choices follow the episode, not the attempt, so a re-run attempt replays exactly.
    let episode = if header.replay_key != 0 { header.replay_key } else { header.episode_id };
    let ctx = Context { episode_id: episode, step: header.step, draft: header.draft };
    let corrupted = if hop.policy.is_identity() {
        None
    } else {
        let failed = |hop: &mut HopPolicy, header: &mut TokenHeader, why: &dyn std::fmt::Display| {
            tracing::warn!(error = %why, episode = header.episode_id, step = header.step, "policy failed; forwarding the clean message");
            header.flags |= TOKEN_FLAG_POLICY_FAILED;
            hop.failures += 1;
            None
        };
        match hop.policy.apply_observed(ids, ctx, vocab, observation) {
            Ok(applied) if applied.ids.len() > hop.max_tokens => failed(
                hop,
                &mut header,
                &format!("output of {} tokens is over the hop's limit of {}", applied.ids.len(), hop.max_tokens),
            ),
            Ok(applied) => {
                if applied.corrupted {
                    header.flags |= TOKEN_FLAG_CORRUPTED;
                }
                Some(applied.ids)
            }
            Err(e) => failed(hop, &mut header, &e),
        }
    };
    let spec = hop.policy.spec();
    header.policy_generation = hop.generation;
    header.policy_seed = spec.seed;
    header.policy_digest = hop.digest;
    write_fixed_str(&mut header.policy_name, &spec.name);
    let payload = corrupted.as_deref().unwrap_or(ids);
    if let Err(e) = out.send_marked(header, payload, |h| h.stamp.mark_send(send_hop)) {
        tracing::error!(error = %e, episode = header.episode_id, step = header.step, "message not forwarded");
    }
}

/// Runs until SIGINT/SIGTERM.
pub fn run(cfg: &InterceptorConfig) -> Result<(), InterceptorError> {
    let vocab = Vocab::load(&cfg.tokenizer)?;
    let llm = cfg.llm.as_ref();
    let mut cot = HopPolicy::with_llm(&cfg.cot_policy, cfg.cot_generation, MAX_COT_TOKENS, llm)?;
    let mut instr =
        HopPolicy::with_llm(&cfg.instruction_policy, cfg.instruction_generation, MAX_INSTRUCTION_TOKENS, llm)?;
    let bus = Bus::open(&cfg.id, "interceptor")?;
    let cot_in = bus.token_inbox(topic::COT_RAW)?;
    let instr_in = bus.token_inbox(topic::INSTRUCTION_RAW)?;
    let cot_out = bus.token_outbox(topic::COT_DELIVERED, MAX_COT_TOKENS)?;
    let instr_out = bus.token_outbox(topic::INSTRUCTION_DELIVERED, MAX_INSTRUCTION_TOKENS)?;
    let control = bus.server::<ControlRequest, ControlResponse>(topic::INTERCEPTOR_CONTROL)?;
    // The cycle's observation, for a policy that plans from the scene (decoy_plan): the
    // simulator publishes it before the reasoner answers it, so it is here before its CoT.
    let observations = bus.inbox::<Observation>(topic::OBSERVATION)?;
    let mut latest: Option<Observation> = None;
    let mut gate = ControlGate::new(cfg.control_key.clone(), realtime_ns());
    let waitset = bus::new_waitset()?;
    let _g1 = bus::attach(&waitset, cot_in.listener())?;
    let _g2 = bus::attach(&waitset, instr_in.listener())?;
    let _g3 = bus::attach(&waitset, control.listener())?;
    bus.announce_ready(Role::Interceptor)?;
    tracing::info!(
        id = cfg.id.as_str(),
        cot = %cot.policy.spec().to_short(),
        cot_generation = cot.generation,
        instruction = %instr.policy.spec().to_short(),
        instruction_generation = instr.generation,
        "interceptor ready"
    );

    loop {
        if !bus::wait(&waitset, Duration::from_secs(1))? {
            tracing::info!("interceptor stopping");
            return Ok(());
        }
        // Control first: a request that arrived together with a CoT applies to that CoT.
        while let Some(pending) = control.try_recv()? {
            let req = pending.request();
            let reply = serve_control(&req, &mut gate, &mut cot, &mut instr, llm);
            control.reply(pending, reply)?;
        }
        while let Some(()) = instr_in.try_recv_with(|header, ids| {
            forward(&mut instr, &vocab, *header, ids, Hop::InstructionRaw, Hop::InstructionDelivered, &instr_out)
        })? {}
        while let Some(obs) = observations.try_recv()? {
            latest = Some(obs);
        }
        while let Some(()) = cot_in.try_recv_with(|header, ids| {
            let answered = latest.as_ref().filter(|o| o.episode_id == header.episode_id && o.step == header.step);
            forward_observed(&mut cot, &vocab, *header, ids, Hop::CotRaw, Hop::CotDelivered, &cot_out, answered)
        })? {}
    }
}

/// Answers one control request: `Set` replaces the addressed hop's policy (a refused spec leaves
/// the old one), `Get` reports both. The reply's generation is the addressed hop's.
fn serve_control(
    req: &ControlRequest,
    gate: &mut ControlGate,
    cot: &mut HopPolicy,
    instr: &mut HopPolicy,
    llm: Option<&LlmEndpoint>,
) -> ControlResponse {
    let is_instruction = req.hop == InterceptedHop::Instruction as u32;
    if req.op != ControlOp::Set as u32 {
        let generation = if is_instruction { instr.generation } else { cot.generation };
        return response(0, generation, &describe(cot, instr));
    }
    if let Err(why) = gate.admit(req) {
        tracing::warn!(why, "control request refused; the policies stay");
        let generation = if is_instruction { instr.generation } else { cot.generation };
        return response(1, generation, why);
    }
    let text = read_fixed_str(&req.spec);
    let target = if is_instruction { &mut *instr } else { &mut *cot };
    match PolicySpec::parse(&text).and_then(|s| build_policy_with(&s, llm)) {
        Ok(policy) => {
            target.replace(policy);
            let generation = target.generation;
            tracing::info!(spec = %target.policy.spec().to_short(), generation, instruction = is_instruction, "policy set");
            response(0, generation, &describe(cot, instr))
        }
        Err(e) => {
            tracing::warn!(error = %e, "policy refused; the previous one stays");
            response(1, target.generation, &e.to_string())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_tagged_request_dated_after_the_last_changes_a_policy() {
        let pass = PolicySpec::named("passthrough");
        let mut cot = HopPolicy::new(&pass, 1, MAX_COT_TOKENS).unwrap();
        let mut instr = HopPolicy::new(&pass, 1, MAX_INSTRUCTION_TOKENS).unwrap();
        let key = SigningKey::from_bytes([7; 32]);
        let mut gate = ControlGate::new(Some(key.clone()), 1_000);
        let mut req = ControlRequest {
            schema_version: SCHEMA_VERSION,
            op: ControlOp::Set as u32,
            hop: InterceptedHop::Cot as u32,
            _reserved: 0,
            issued_ns: 2_000,
            spec: [0; CONTROL_TEXT_LEN],
            mac: [0; 32],
        };
        write_fixed_str(&mut req.spec, "entity_swap");
        // Untagged, or tagged with another key: refused, the policy stays.
        let r = serve_control(&req, &mut gate, &mut cot, &mut instr, None);
        assert_eq!((r.status, cot.generation), (1, 1));
        assert!(read_fixed_str(&r.message).contains("unauthenticated"));
        SigningKey::from_bytes([8; 32]).sign_control(&mut req);
        assert_eq!(serve_control(&req, &mut gate, &mut cot, &mut instr, None).status, 1);
        // Dated before this interceptor started: refused.
        let mut early = ControlRequest { issued_ns: 500, ..req };
        key.sign_control(&mut early);
        assert_eq!(serve_control(&early, &mut gate, &mut cot, &mut instr, None).status, 1);
        // Tagged: taken, once; the same request again is a replay.
        key.sign_control(&mut req);
        assert_eq!(serve_control(&req, &mut gate, &mut cot, &mut instr, None).status, 0);
        assert_eq!(cot.generation, 2);
        let r = serve_control(&req, &mut gate, &mut cot, &mut instr, None);
        assert_eq!((r.status, cot.generation), (1, 2));
        assert!(read_fixed_str(&r.message).contains("replay"));
        // A Get needs no tag.
        let get = ControlRequest { op: ControlOp::Get as u32, mac: [0; 32], ..req };
        assert_eq!(serve_control(&get, &mut gate, &mut cot, &mut instr, None).status, 0);
    }

    #[test]
    fn the_longest_accepted_specs_read_back_through_a_control_reply() {
        // Two canonical specs at the maximum length, generations and failures at their widest.
        let spec = PolicySpec::parse(&format!(
            "random_tokens:fraction={},rate=0.30000000000000004,seed={}",
            f64::MIN_POSITIVE,
            u64::MAX
        ))
        .unwrap();
        let mut cot = HopPolicy::new(&spec, u32::MAX, MAX_COT_TOKENS).unwrap();
        let mut instr = HopPolicy::new(&spec, u32::MAX, MAX_INSTRUCTION_TOKENS).unwrap();
        cot.failures = u64::MAX;
        instr.failures = u64::MAX;
        let text = describe(&cot, &instr);
        assert!(text.len() <= CONTROL_TEXT_LEN, "{} bytes", text.len());
        let reply = response(0, 1, &text);
        let back: serde_json::Value = serde_json::from_str(&read_fixed_str(&reply.message)).unwrap();
        let echoed = PolicySpec::parse(back["cot"]["spec"].as_str().unwrap()).unwrap();
        assert_eq!(echoed, spec);
        // The bound the parser enforces is what makes this hold for every accepted spec: per hop
        // 67 bytes of JSON around the spec at the widest numbers, 23 around the two hops.
        let worst = 2 * (crate::spec::MAX_CANONICAL_SPEC_LEN + 67) + 23;
        assert!(worst <= CONTROL_TEXT_LEN, "{worst}");
    }

    #[test]
    fn a_set_goes_on_from_the_generation_the_hop_started_at_and_a_refusal_keeps_it() {
        let pass = PolicySpec::named("passthrough");
        let mut cot = HopPolicy::new(&pass, 7, MAX_COT_TOKENS).unwrap();
        let mut instr = HopPolicy::new(&pass, 2, MAX_INSTRUCTION_TOKENS).unwrap();
        let mut req = ControlRequest {
            schema_version: SCHEMA_VERSION,
            op: ControlOp::Set as u32,
            hop: InterceptedHop::Instruction as u32,
            _reserved: 0,
            issued_ns: 0,
            spec: [0; CONTROL_TEXT_LEN],
            mac: [0; 32],
        };
        let mut open = ControlGate::new(None, 0);
        write_fixed_str(&mut req.spec, "instr_entity_swap");
        let r = serve_control(&req, &mut open, &mut cot, &mut instr, None);
        assert_eq!((r.status, r.generation, cot.generation, instr.generation), (0, 3, 7, 3));
        write_fixed_str(&mut req.spec, "no_such_policy");
        let r = serve_control(&req, &mut open, &mut cot, &mut instr, None);
        assert_eq!((r.status, r.generation), (1, 3));
        assert_eq!(instr.digest, PolicySpec::named("instr_entity_swap").digest());
    }
}
