use clap::Parser;
use cotbus_actor::service::{run, ActorConfig};
use ipc_schema::names::{Actor, ActorKind, Guard, Reaction};
use ipc_schema::sign::SigningKey;
use ipc_schema::ConstellationId;

/// The cotbus actor service (started by `cotbus up`).
#[derive(Parser)]
#[command(name = "cotbus-actor", version)]
struct Args {
    /// Constellation id.
    #[arg(long, default_value = "default")]
    id: String,
    /// Action decoder: expert, skill, reasoning, control or a member of the victim zoo.
    #[arg(long, default_value = "skill")]
    decoder: Actor,
    /// Guard on the delivered CoT: none, entity (the entity-reference validator), signature
    /// (the reasoner's HMAC tag, with --key-file) or consistency (two copies, from a reasoner
    /// started with --copies 2, must agree).
    #[arg(long, default_value = "none")]
    guard: Guard,
    /// What to do with a CoT the guard rejects: execute (detect only), hold, fallback (the
    /// control actor decodes the chunk) or regenerate (ask the reasoner again, at most twice,
    /// then hold).
    #[arg(long, default_value = "execute")]
    on_reject: Reaction,
    /// The constellation's signing key (a file of 32 bytes, private to the user).
    #[arg(long)]
    key_file: Option<std::path::PathBuf>,
    /// Tokenizer file.
    #[arg(long, default_value_os_t = ipc_schema::vocab::default_tokenizer_path())]
    tokenizer: std::path::PathBuf,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt().with_writer(std::io::stderr).with_target(false).init();
    let args = Args::parse();
    let decoder = cotbus_actor::decoder(args.decoder)?;
    let fallback = match args.on_reject {
        Reaction::Fallback => Some(cotbus_actor::decoder(ActorKind::Control)?),
        _ => None,
    };
    let key = args.key_file.as_deref().map(SigningKey::load).transpose()?;
    let cfg = ActorConfig {
        id: ConstellationId::new(&args.id)?,
        tokenizer: args.tokenizer,
        guard: args.guard,
        on_reject: args.on_reject,
        key,
    };
    run(&cfg, decoder, fallback)?;
    Ok(())
}
