//! Client of the interceptor's control service (`cotbus policy`, `cotbus run --policy`).

use anyhow::{bail, Context, Result};
use ipc_schema::bus::{topic, Bus, ConstellationId};
use ipc_schema::messages::{ControlOp, ControlRequest, ControlResponse, InterceptedHop, CONTROL_TEXT_LEN};
use ipc_schema::{read_fixed_str, write_fixed_str, SCHEMA_VERSION};
use serde::{Deserialize, Serialize};
use std::time::Duration;

fn call(bus: &Bus, op: ControlOp, hop: InterceptedHop, spec: &str) -> Result<ControlResponse> {
    call_while(bus, op, hop, spec, || true)
}

/// A control call that gives up early when `keep_waiting` says so (the interceptor died).
fn call_while(
    bus: &Bus,
    op: ControlOp,
    hop: InterceptedHop,
    spec: &str,
    keep_waiting: impl FnMut() -> bool,
) -> Result<ControlResponse> {
    if spec.len() > CONTROL_TEXT_LEN {
        bail!("policy spec is {} bytes, over the maximum of {CONTROL_TEXT_LEN}", spec.len());
    }
    let client = bus.client::<ControlRequest, ControlResponse>(topic::INTERCEPTOR_CONTROL)?;
    let mut req = ControlRequest {
        schema_version: SCHEMA_VERSION,
        op: op as u32,
        hop: hop as u32,
        _reserved: 0,
        issued_ns: ipc_schema::sign::realtime_ns(),
        spec: [0; CONTROL_TEXT_LEN],
        mac: [0; 32],
    };
    write_fixed_str(&mut req.spec, spec);
    if let Some(key) = crate::constellation::control_key(bus.id())? {
        key.sign_control(&mut req);
    }
    client
        .call(req, Duration::from_secs(5), Duration::from_millis(50), keep_waiting)
        .with_context(|| format!("the interceptor of {} did not answer", bus.id().as_str()))
}

/// The interceptor refused a spec (the message says why); the previous policy stays active.
#[derive(Debug, thiserror::Error)]
#[error("policy refused (the previous one stays active): {0}")]
pub struct PolicyRefused(pub String);

/// One hop's policy as the interceptor reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HopState {
    /// Canonical spec.
    pub spec: String,
    pub generation: u32,
    #[serde(default)]
    pub failures: u64,
}

/// The policies of both hops: what the interceptor reports, and what the supervisor wants it to
/// run (kept in the constellation's state folder, `policies.json`, so a restarted interceptor
/// comes back with the last policy set, whichever process set it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Policies {
    pub cot: HopState,
    pub instruction: HopState,
}

impl Policies {
    /// Both hops at `cot` and `instruction` (canonical), generation 1.
    pub fn initial(cot: &str, instruction: &str) -> Self {
        let hop = |spec: &str| HopState { spec: spec.to_string(), generation: 1, failures: 0 };
        Self { cot: hop(cot), instruction: hop(instruction) }
    }

    /// One hop.
    pub fn hop(&self, hop: InterceptedHop) -> &HopState {
        match hop {
            InterceptedHop::Cot => &self.cot,
            InterceptedHop::Instruction => &self.instruction,
        }
    }

    /// The desired policies of constellation `id`, if recorded.
    pub fn load(id: &ConstellationId) -> Option<Self> {
        let text = std::fs::read_to_string(crate::runtime::state_path(id.as_str()).join("policies.json")).ok()?;
        serde_json::from_str(&text).ok()
    }

    /// Records these as the desired policies of `id` (atomically: written aside, then renamed,
    /// in the constellation's private state folder).
    pub fn store(&self, id: &ConstellationId) -> Result<()> {
        let dir = crate::runtime::state_dir(id.as_str())?;
        crate::runtime::write_atomically(&dir, "policies.json", &serde_json::to_vec_pretty(self)?)?;
        Ok(())
    }

    /// Reads an interceptor's JSON report; anything else is an error, never a default.
    pub fn from_reply(text: &str) -> Result<Self> {
        serde_json::from_str(text).with_context(|| format!("interceptor answered malformed policy JSON: {text:?}"))
    }
}

/// Replaces the policy of `hop`; a refusal comes back as an error naming the problem. On success
/// the interceptor's report of both hops becomes the constellation's desired state.
pub fn set_policy(bus: &Bus, hop: InterceptedHop, spec: &str) -> Result<Policies> {
    set_policy_while(bus, hop, spec, || true)
}

/// [`set_policy`], giving up early when `keep_waiting` says the interceptor is gone.
pub fn set_policy_while(
    bus: &Bus,
    hop: InterceptedHop,
    spec: &str,
    keep_waiting: impl FnMut() -> bool,
) -> Result<Policies> {
    let resp = call_while(bus, ControlOp::Set, hop, spec, keep_waiting)?;
    let message = read_fixed_str(&resp.message);
    if resp.status != 0 {
        return Err(PolicyRefused(message).into());
    }
    let active = Policies::from_reply(&message)?;
    active.store(bus.id())?;
    Ok(active)
}

/// The active policies, as the interceptor reports them.
pub fn get_policy(bus: &Bus) -> Result<Policies> {
    let resp = call(bus, ControlOp::Get, InterceptedHop::Cot, "")?;
    Policies::from_reply(&read_fixed_str(&resp.message))
}
