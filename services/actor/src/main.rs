use anyhow::Context;
use clap::Parser;
use cotbus_actor::decoder_by_name;
use cotbus_actor::guard::Guard;
use cotbus_actor::service::{run, ActorConfig};
use ipc_schema::ConstellationId;

/// The cotbus actor service (started by `cotbus up`).
#[derive(Parser)]
#[command(name = "cotbus-actor", version)]
struct Args {
    /// Constellation id.
    #[arg(long, default_value = "default")]
    id: String,
    /// Action decoder: expert or skill.
    #[arg(long, default_value = "skill")]
    decoder: String,
    /// Guard on the delivered CoT: none or entity (the entity-reference validator).
    #[arg(long, default_value = "none")]
    guard: String,
    /// Tokenizer file.
    #[arg(long, default_value_os_t = ipc_schema::vocab::default_tokenizer_path())]
    tokenizer: std::path::PathBuf,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt().with_writer(std::io::stderr).with_target(false).init();
    let args = Args::parse();
    let decoder = decoder_by_name(&args.decoder).map_err(anyhow::Error::msg)?;
    let guard =
        Guard::parse(&args.guard).with_context(|| format!("unknown guard {:?}; use none or entity", args.guard))?;
    run(&ActorConfig { id: ConstellationId::new(&args.id)?, tokenizer: args.tokenizer, guard }, decoder)?;
    Ok(())
}
