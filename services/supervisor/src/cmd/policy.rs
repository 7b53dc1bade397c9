//! `cotbus policy set|get|list`: change or read the running interceptor's policy.

use crate::control;
use anyhow::Result;
use ipc_schema::names::InterceptedHop;

/// `cotbus policy`'s subcommands.
#[derive(clap::Subcommand)]
pub enum Action {
    /// Replace the active policy; a malformed spec is refused and the old policy stays.
    Set {
        spec: String,
        /// Which hop: cot or instruction.
        #[arg(long, default_value = "cot")]
        hop: InterceptedHop,
        #[command(flatten)]
        target: super::Target,
    },
    /// Print the active policies.
    Get(super::Target),
    /// List the known policies.
    List,
    /// The cost of each policy on a long CoT (a benchmark figure).
    Bench {
        #[arg(long, default_value_t = 4096)]
        tokens: usize,
        #[arg(long, default_value_t = 200)]
        samples: usize,
    },
}

pub fn run(action: &Action) -> Result<()> {
    match action {
        Action::Set { spec, hop, target } => set(&target.id()?, spec, *hop),
        Action::Get(target) => get(&target.id()?),
        Action::List => {
            list();
            Ok(())
        }
        Action::Bench { tokens, samples } => super::corrupt::bench(*tokens, *samples),
    }
}

/// `policy set SPEC [--hop cot|instruction]`.
pub fn set(id: &str, spec: &str, hop: InterceptedHop) -> Result<()> {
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
