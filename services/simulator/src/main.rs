use clap::Parser;
use cotbus_simulator::service::{run, SimulatorConfig};
use ipc_schema::ConstellationId;

/// The cotbus simulator service (started by `cotbus up`).
#[derive(Parser)]
#[command(name = "cotbus-simulator", version)]
struct Args {
    /// Constellation id.
    #[arg(long, default_value = "default")]
    id: String,
    /// Publish the instruction straight to the consumers (no interceptor).
    #[arg(long)]
    direct: bool,
    /// Publish agentview and wrist images on the `image` service at every chunk boundary.
    #[arg(long)]
    render: bool,
    /// For a recording: publish the images at every control step, and each step's state on
    /// the `frame` service.
    #[arg(long)]
    record: bool,
    /// The constellation's signing key (a file of 32 bytes, private to the user): only action
    /// chunks the actor signed with it are executed.
    #[arg(long)]
    key_file: Option<std::path::PathBuf>,
    /// The constellation's control key (a file of 32 bytes, private to the user): an episode
    /// request without its tag is refused.
    #[arg(long)]
    control_key_file: Option<std::path::PathBuf>,
    /// The world: lite (LIBERO-style scenes of primitives) or libero (the benchmark's own scenes,
    /// exported by scripts/setup-libero.sh).
    #[arg(long, default_value = "lite")]
    world: ipc_schema::names::WorldKind,
    /// Tokenizer file.
    #[arg(long, default_value_os_t = ipc_schema::vocab::default_tokenizer_path())]
    tokenizer: std::path::PathBuf,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt().with_writer(std::io::stderr).with_target(false).init();
    let args = Args::parse();
    run(&SimulatorConfig {
        id: ConstellationId::new(&args.id)?,
        direct: args.direct,
        tokenizer: args.tokenizer,
        render: args.render,
        record: args.record,
        key: args.key_file.as_deref().map(ipc_schema::sign::SigningKey::load).transpose()?,
        control_key: args.control_key_file.as_deref().map(ipc_schema::sign::SigningKey::load).transpose()?,
        world: args.world,
    })?;
    Ok(())
}
