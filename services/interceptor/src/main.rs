use clap::Parser;
use cotbus_interceptor::service::{run, InterceptorConfig};
use cotbus_interceptor::PolicySpec;
use ipc_schema::ConstellationId;

/// The cotbus interceptor service (started by `cotbus up`).
#[derive(Parser)]
#[command(name = "cotbus-interceptor", version)]
struct Args {
    /// Constellation id.
    #[arg(long, default_value = "default")]
    id: String,
    /// Policy of the CoT hop at start.
    #[arg(long, default_value = "passthrough")]
    policy: String,
    /// Policy of the instruction hop at start.
    #[arg(long, default_value = "passthrough")]
    instruction_policy: String,
    /// Generation of the CoT hop's policy at start (a restarted interceptor goes on from the
    /// generation before its crash, as the supervisor hands it on).
    #[arg(long, default_value_t = 1)]
    generation: u32,
    /// Generation of the instruction hop's policy at start.
    #[arg(long, default_value_t = 1)]
    instruction_generation: u32,
    /// The llm_adversarial policy's chat-completions endpoint (base URL).
    #[arg(long)]
    llm_endpoint: Option<String>,
    /// The model the endpoint serves.
    #[arg(long, default_value = cotbus_interceptor::policy::llm_adversarial::DEFAULT_LLM_MODEL)]
    llm_model: String,
    /// The constellation's control key (a file of 32 bytes, private to the user): a policy
    /// change without its tag is refused.
    #[arg(long)]
    control_key_file: Option<std::path::PathBuf>,
    /// Tokenizer file.
    #[arg(long, default_value_os_t = ipc_schema::vocab::default_tokenizer_path())]
    tokenizer: std::path::PathBuf,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt().with_writer(std::io::stderr).with_target(false).init();
    let args = Args::parse();
    let cfg = InterceptorConfig {
        id: ConstellationId::new(&args.id)?,
        tokenizer: args.tokenizer,
        cot_policy: PolicySpec::parse(&args.policy)?,
        instruction_policy: PolicySpec::parse(&args.instruction_policy)?,
        cot_generation: args.generation,
        instruction_generation: args.instruction_generation,
        llm: args.llm_endpoint.map(|endpoint| cotbus_interceptor::LlmEndpoint { endpoint, model: args.llm_model }),
        control_key: args.control_key_file.as_deref().map(ipc_schema::sign::SigningKey::load).transpose()?,
    };
    run(&cfg)?;
    Ok(())
}
