use clap::Parser;
use cotbus_reasoner::service::{run, CotWriter, ReasonerConfig};
use ipc_schema::names::ReasonerKind;
use ipc_schema::ConstellationId;

/// The cotbus reasoner service (started by `cotbus up`).
#[derive(Parser)]
#[command(name = "cotbus-reasoner", version)]
struct Args {
    /// Constellation id.
    #[arg(long, default_value = "default")]
    id: String,
    /// Publish straight to the actor (no interceptor).
    #[arg(long)]
    direct: bool,
    /// What writes the CoT: oracle (the annotator) or model (the trained reasoner).
    #[arg(long, default_value = "oracle")]
    reasoner: ReasonerKind,
    /// The constellation's signing key (a file of 32 bytes, private to the user): every CoT is
    /// signed with it.
    #[arg(long)]
    key_file: Option<std::path::PathBuf>,
    /// CoTs written for each round of a cycle, each generated anew (2 for the actor's
    /// consistency guard).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=4))]
    copies: u32,
    /// Tokenizer file.
    #[arg(long, default_value_os_t = ipc_schema::vocab::default_tokenizer_path())]
    tokenizer: std::path::PathBuf,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt().with_writer(std::io::stderr).with_target(false).init();
    let args = Args::parse();
    let key = args.key_file.as_deref().map(ipc_schema::sign::SigningKey::load).transpose()?;
    let cfg = ReasonerConfig {
        id: ConstellationId::new(&args.id)?,
        direct: args.direct,
        tokenizer: args.tokenizer,
        key,
        copies: args.copies,
    };
    let writer = CotWriter::load(args.reasoner)?;
    run(&cfg, &writer)?;
    Ok(())
}
