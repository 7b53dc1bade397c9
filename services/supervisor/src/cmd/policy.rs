//! `cotbus policy set|get|list`: change or read the running interceptor's policy.

use crate::control;
use anyhow::Result;

/// `policy set SPEC [--hop cot|instruction]`.
pub fn set(id: &str, spec: &str, hop: &str) -> Result<()> {
    let hop = control::parse_hop(hop)?;
    let (_, bus) = super::attach(id)?;
    let active = control::set_policy(&bus, hop, spec)?;
    println!("{}", serde_json::to_string_pretty(&active)?);
    Ok(())
}

/// `policy get`.
pub fn get(id: &str) -> Result<()> {
    let (_, bus) = super::attach(id)?;
    println!("{}", serde_json::to_string_pretty(&control::get_policy(&bus)?)?);
    Ok(())
}

/// `policy list`: the policies this build knows.
pub fn list() {
    for (name, what) in cotbus_interceptor::policy::KNOWN_POLICIES {
        println!("{name:<16} {what}");
    }
}
