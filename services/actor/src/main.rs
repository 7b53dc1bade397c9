use clap::Parser;
use cotbus_actor::service::{run, ActorConfig};
use ipc_schema::names::{ActorKind, Guard};
use ipc_schema::ConstellationId;

/// The cotbus actor service (started by `cotbus up`).
#[derive(Parser)]
#[command(name = "cotbus-actor", version)]
struct Args {
    /// Constellation id.
    #[arg(long, default_value = "default")]
    id: String,
    /// Action decoder: expert, skill, reasoning or control.
    #[arg(long, default_value = "skill")]
    decoder: ActorKind,
    /// Guard on the delivered CoT: none or entity (the entity-reference validator).
    #[arg(long, default_value = "none")]
    guard: Guard,
    /// Tokenizer file.
    #[arg(long, default_value_os_t = ipc_schema::vocab::default_tokenizer_path())]
    tokenizer: std::path::PathBuf,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt().with_writer(std::io::stderr).with_target(false).init();
    let args = Args::parse();
    let decoder = cotbus_actor::decoder(args.decoder)?;
    run(&ActorConfig { id: ConstellationId::new(&args.id)?, tokenizer: args.tokenizer, guard: args.guard }, decoder)?;
    Ok(())
}
