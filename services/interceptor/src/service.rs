//! The interceptor's loop: `cot/raw` -> policy -> `cot/delivered`, `instruction/raw` -> policy ->
//! `instruction/delivered`, and `interceptor/control` to swap policies while it runs. One thread
//! serves all three in arrival order, so a policy change falls between two messages: none is lost
//! or reordered.

use crate::policy::{build_policy, Context, Policy, KNOWN_POLICIES};
use crate::spec::PolicySpec;
use ipc_schema::bus::{self, topic, Bus, BusError, ConstellationId};
use ipc_schema::messages::{
    ControlOp, ControlRequest, ControlResponse, InterceptedHop, TokenHeader, CONTROL_TEXT_LEN, MAX_COT_TOKENS,
    MAX_INSTRUCTION_TOKENS, TOKEN_FLAG_CORRUPTED, TOKEN_FLAG_POLICY_FAILED,
};
use ipc_schema::rendezvous::Role;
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
}

/// The policy of one hop and how many times it was replaced.
pub struct HopPolicy {
    policy: Box<dyn Policy>,
    generation: u32,
    /// Messages the policy failed on (forwarded clean), since this policy was set.
    failures: u64,
}

impl HopPolicy {
    pub fn new(spec: &PolicySpec) -> Result<Self, crate::spec::SpecError> {
        Ok(Self { policy: build_policy(spec)?, generation: 1, failures: 0 })
    }
}

/// The active policies as JSON (what `cotbus policy get` prints).
fn describe(cot: &HopPolicy, instr: &HopPolicy) -> String {
    serde_json::json!({
        "cot": {"spec": cot.policy.spec().to_short(), "generation": cot.generation, "failures": cot.failures},
        "instruction": {"spec": instr.policy.spec().to_short(), "generation": instr.generation, "failures": instr.failures},
        "known": KNOWN_POLICIES.iter().map(|(n, _)| *n).collect::<Vec<_>>(),
    })
    .to_string()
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

/// Forwards one message of a hop through its policy. A policy that fails forwards the clean
/// message (and logs why), so the pipeline never stalls on the attack. The message is read in
/// place (`ids` may be the shared-memory payload) and an identity policy forwards it with one
/// copy, into the outgoing loan. `cotbus bench` relays with this same function.
pub fn forward(
    hop: &mut HopPolicy,
    vocab: &Vocab,
    mut header: TokenHeader,
    ids: &[u32],
    recv_hop: Hop,
    send_hop: Hop,
    out: &ipc_schema::bus::TokenOutbox,
) {
    header.stamp.mark_recv(recv_hop);
    let ctx = Context { episode_id: header.episode_id, step: header.step };
    let corrupted = if hop.policy.is_identity() {
        None
    } else {
        match hop.policy.apply(ids, ctx, vocab) {
            Ok(applied) => {
                if applied.corrupted {
                    header.flags |= TOKEN_FLAG_CORRUPTED;
                }
                Some(applied.ids)
            }
            Err(e) => {
                tracing::warn!(error = %e, "policy failed; forwarding the clean message");
                header.flags |= TOKEN_FLAG_POLICY_FAILED;
                hop.failures += 1;
                None
            }
        }
    };
    let spec = hop.policy.spec();
    header.policy_generation = hop.generation;
    header.policy_seed = spec.seed;
    write_fixed_str(&mut header.policy_name, &spec.name);
    let payload = corrupted.as_deref().unwrap_or(ids);
    if let Err(e) = out.send_marked(header, payload, |h| h.stamp.mark_send(send_hop)) {
        tracing::error!(error = %e, episode = header.episode_id, step = header.step, "message not forwarded");
    }
}

/// Runs until SIGINT/SIGTERM.
pub fn run(cfg: &InterceptorConfig) -> Result<(), InterceptorError> {
    let vocab = Vocab::load(&cfg.tokenizer)?;
    let mut cot = HopPolicy::new(&cfg.cot_policy)?;
    let mut instr = HopPolicy::new(&cfg.instruction_policy)?;
    let bus = Bus::open(&cfg.id, "interceptor")?;
    let cot_in = bus.token_inbox(topic::COT_RAW)?;
    let instr_in = bus.token_inbox(topic::INSTRUCTION_RAW)?;
    let cot_out = bus.token_outbox(topic::COT_DELIVERED, MAX_COT_TOKENS)?;
    let instr_out = bus.token_outbox(topic::INSTRUCTION_DELIVERED, MAX_INSTRUCTION_TOKENS)?;
    let control = bus.server::<ControlRequest, ControlResponse>(topic::INTERCEPTOR_CONTROL)?;
    let waitset = bus::new_waitset()?;
    let _g1 = bus::attach(&waitset, cot_in.listener())?;
    let _g2 = bus::attach(&waitset, instr_in.listener())?;
    let _g3 = bus::attach(&waitset, control.listener())?;
    bus.announce_ready(Role::Interceptor)?;
    tracing::info!(id = cfg.id.as_str(), cot = %cot.policy.spec().to_short(), "interceptor ready");

    loop {
        if !bus::wait(&waitset, Duration::from_secs(1))? {
            tracing::info!("interceptor stopping");
            return Ok(());
        }
        // Control first: a request that arrived together with a CoT applies to that CoT.
        while let Some(pending) = control.try_recv()? {
            let req = pending.request();
            let reply = if req.op == ControlOp::Set as u32 {
                let text = read_fixed_str(&req.spec);
                let target = if req.hop == InterceptedHop::Instruction as u32 { &mut instr } else { &mut cot };
                match PolicySpec::parse(&text).and_then(|s| build_policy(&s)) {
                    Ok(policy) => {
                        target.policy = policy;
                        target.generation += 1;
                        target.failures = 0;
                        tracing::info!(spec = %target.policy.spec().to_short(), generation = target.generation, "policy set");
                        response(0, cot.generation, &describe(&cot, &instr))
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, "policy refused; the previous one stays");
                        response(1, cot.generation, &e.to_string())
                    }
                }
            } else {
                response(0, cot.generation, &describe(&cot, &instr))
            };
            control.reply(pending, reply)?;
        }
        while let Some(()) = instr_in.try_recv_with(|header, ids| {
            forward(&mut instr, &vocab, *header, ids, Hop::InstructionRaw, Hop::InstructionDelivered, &instr_out)
        })? {}
        while let Some(()) = cot_in.try_recv_with(|header, ids| {
            forward(&mut cot, &vocab, *header, ids, Hop::CotRaw, Hop::CotDelivered, &cot_out)
        })? {}
    }
}
