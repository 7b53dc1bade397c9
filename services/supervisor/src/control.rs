//! Client of the interceptor's control service (`cotbus policy`, `cotbus run --policy`).

use anyhow::{bail, Context, Result};
use ipc_schema::bus::{topic, Bus};
use ipc_schema::messages::{ControlOp, ControlRequest, ControlResponse, InterceptedHop, CONTROL_TEXT_LEN};
use ipc_schema::{read_fixed_str, write_fixed_str, SCHEMA_VERSION};
use std::time::Duration;

/// Which hop a policy command addresses, by name (`cot`, `instruction`).
pub fn parse_hop(name: &str) -> Result<InterceptedHop> {
    match name {
        "cot" => Ok(InterceptedHop::Cot),
        "instruction" => Ok(InterceptedHop::Instruction),
        other => bail!("unknown hop {other:?}: use cot or instruction"),
    }
}

fn call(bus: &Bus, op: ControlOp, hop: InterceptedHop, spec: &str) -> Result<ControlResponse> {
    if spec.len() > CONTROL_TEXT_LEN {
        bail!("policy spec is {} bytes, over the maximum of {CONTROL_TEXT_LEN}", spec.len());
    }
    let client = bus.client::<ControlRequest, ControlResponse>(topic::INTERCEPTOR_CONTROL)?;
    let mut req = ControlRequest {
        schema_version: SCHEMA_VERSION,
        op: op as u32,
        hop: hop as u32,
        _reserved: 0,
        spec: [0; CONTROL_TEXT_LEN],
    };
    write_fixed_str(&mut req.spec, spec);
    client
        .call(req, Duration::from_secs(5), Duration::from_millis(100), || true)
        .with_context(|| format!("the interceptor of {} did not answer", bus.id().as_str()))
}

/// Replaces the policy of `hop`; a refusal comes back as an error naming the problem.
pub fn set_policy(bus: &Bus, hop: InterceptedHop, spec: &str) -> Result<String> {
    let resp = call(bus, ControlOp::Set, hop, spec)?;
    let message = read_fixed_str(&resp.message);
    if resp.status != 0 {
        bail!("policy refused (the previous one stays active): {message}");
    }
    Ok(message)
}

/// The active policies, as the interceptor's JSON.
pub fn get_policy(bus: &Bus) -> Result<serde_json::Value> {
    let resp = call(bus, ControlOp::Get, InterceptedHop::Cot, "")?;
    let text = read_fixed_str(&resp.message);
    serde_json::from_str(&text).with_context(|| format!("interceptor answered malformed JSON: {text}"))
}
