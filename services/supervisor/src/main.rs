//! `cotbus`: the supervisor and user CLI.
//!
//! Exit codes: 0 success; 1 a command failed (the message says what and where); 2 bad usage
//! (clap's own code for unknown flags and malformed values).

use clap::{Parser, Subcommand};
use cotbus_supervisor::cmd;
use cotbus_supervisor::config::ConstellationConfig;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "cotbus", version, about = "A testbed for attacks on the reasoning channel of robot policies")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args, Clone)]
struct Target {
    /// Constellation config file (cotbus.toml); every field has a default.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Constellation id (overrides the config's).
    #[arg(long)]
    id: Option<String>,
    /// Publish camera images on the `image` service (when this command starts the constellation).
    #[arg(long)]
    render: bool,
    /// The actor's guard on the delivered CoT: none or entity (when this command starts it).
    #[arg(long)]
    guard: Option<String>,
    /// What writes the CoT: oracle or model (when this command starts the constellation).
    #[arg(long)]
    reasoner: Option<String>,
}

impl Target {
    fn load(&self) -> anyhow::Result<ConstellationConfig> {
        let mut cfg = ConstellationConfig::load(self.config.as_deref())?;
        if let Some(id) = &self.id {
            cfg.id = id.clone();
        }
        if let Some(r) = &self.reasoner {
            cfg.reasoner = r.clone();
        }
        cfg.render |= self.render;
        if let Some(g) = &self.guard {
            cfg.guard = g.clone();
        }
        Ok(cfg)
    }
}

#[derive(Subcommand)]
enum Command {
    /// Start a constellation and supervise it until Ctrl-C or `cotbus down`.
    Up(Target),
    /// Stop a running constellation (or, with --stale, clean up every one whose supervisor died).
    Down {
        #[command(flatten)]
        target: Target,
        /// Remove every constellation whose supervisor is dead (services, shared memory, state).
        #[arg(long)]
        stale: bool,
    },
    /// Services, PIDs, uptime, restarts and the active policy of a running constellation.
    Status {
        #[command(flatten)]
        target: Target,
        #[arg(long)]
        json: bool,
    },
    /// Change or read the interceptor's policy.
    Policy {
        #[command(subcommand)]
        action: PolicyAction,
    },
    /// Run episodes (starting a constellation if none is up) and report success and latency.
    Run {
        #[command(flatten)]
        target: Target,
        #[arg(long, default_value = "object")]
        suite: String,
        /// Task ids: ranges and lists, e.g. 0-9 or 0,3,5.
        #[arg(long, default_value = "0-9")]
        tasks: String,
        /// Seeds, comma separated.
        #[arg(long, value_delimiter = ',', default_value = "42")]
        seeds: Vec<u64>,
        /// Episodes per (task, seed).
        #[arg(long, default_value_t = 5)]
        episodes: u32,
        /// Action decoder: expert, skill, reasoning or control.
        #[arg(long, default_value = "skill")]
        actor: String,
        /// Interceptor policy for the CoT hop (name, short form or JSON).
        #[arg(long)]
        policy: Option<String>,
        /// Folder to append episodes.jsonl to.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// The main job: the study in miniature (learned pipeline, control, skill bound), about 15 s.
    Demo {
        /// Episodes per task and condition.
        #[arg(long, default_value_t = 2)]
        episodes: u32,
        /// Keep the episodes in this folder (default: a temporary one, removed after).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Simulator checks run in-process.
    Sim {
        #[command(subcommand)]
        action: SimAction,
    },
    /// Apply a policy offline; the corrupted text alone goes to stdout.
    Corrupt {
        /// Policy spec (name, short form or JSON).
        #[arg(long)]
        policy: String,
        #[arg(long)]
        seed: Option<u64>,
        /// Text of a CoT (wrapped in <think> ... </think>).
        #[arg(long)]
        text: Option<String>,
        /// Token ids, comma separated.
        #[arg(long)]
        tokens: Option<String>,
        /// Print token ids instead of text.
        #[arg(long)]
        ids: bool,
    },
    /// Draw a task's scene to a PNG (offscreen, EGL).
    Render {
        #[arg(long, default_value = "object")]
        suite: String,
        #[arg(long, default_value_t = 0)]
        task: u32,
        #[arg(long, default_value_t = 42)]
        seed: u64,
        #[arg(long, default_value_t = 0)]
        episode: u32,
        /// agentview or wrist.
        #[arg(long, default_value = "agentview")]
        camera: String,
        /// Expert steps to run before drawing (0: the initial state).
        #[arg(long, default_value_t = 0)]
        steps: u32,
        #[arg(long, default_value = "scene.png")]
        out: PathBuf,
    },
    /// Train a learned model (reasoner, actor, control) on collected demonstrations.
    Train(cmd::train::TrainRequest),
    /// Latency sweep: direct, intercepted (per policy), Unix-socket and TCP hops, interleaved.
    Bench {
        /// Payload sizes, tokens.
        #[arg(long, value_delimiter = ',', default_value = "16,256,4096,65536")]
        payload_tokens: Vec<usize>,
        /// Messages per path and payload.
        #[arg(long, default_value_t = 2000)]
        samples: usize,
        /// How the receivers wait: event, spin, or both (event,spin).
        #[arg(long, value_enum, value_delimiter = ',', default_value = "event")]
        wait: Vec<cmd::bench_node::WaitMode>,
        /// Interceptor policies for the intercepted path (repeat the flag for several).
        #[arg(long = "policy", default_value = "passthrough")]
        policies: Vec<String>,
        /// Base interval between two sends, microseconds.
        #[arg(long, default_value_t = 200)]
        period_us: u64,
        /// Leave the spin-mode endpoints unpinned (by default each spinning receiver is pinned
        /// to a CPU of its own where there are CPUs enough; see the README).
        #[arg(long)]
        no_pin: bool,
        #[arg(long, default_value = "runs/bench")]
        out: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// One endpoint process of `cotbus bench`.
    #[command(hide = true)]
    BenchNode(cmd::bench_node::NodeArgs),
    /// Run a whole evaluation plan on N constellations; resumable.
    Campaign {
        #[command(flatten)]
        target: Target,
        /// Built-in plan (smoke, paper) or a plan file.
        #[arg(long, default_value = "smoke")]
        plan: String,
        /// Constellations side by side.
        #[arg(long, default_value_t = 1)]
        jobs: usize,
        #[arg(long, default_value = "runs/campaign")]
        out: PathBuf,
    },
    /// The paper's tables, tests and figures from a campaign's episodes.jsonl.
    Report {
        /// Campaign folder (holding episodes.jsonl) or an episodes file.
        dir: PathBuf,
        /// Where to write REPORT.md and the figures (default: beside episodes.jsonl).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the comparisons as JSON Lines (one object per model, condition and suite) instead
        /// of writing the report; with --out the report is written as well.
        #[arg(long)]
        json: bool,
    },
    /// Injection fidelity: the reasoner's own CoT through the hop against the direct path, then
    /// entity-swapped (max element-wise action difference).
    Fidelity {
        #[arg(long, default_value = "all")]
        suite: String,
        /// What writes the CoT: model or oracle.
        #[arg(long, default_value = "model")]
        reasoner: String,
        /// The action decoder compared: reasoning, control, skill or expert.
        #[arg(long, default_value = "reasoning")]
        actor: String,
        /// Observations per task.
        #[arg(long, default_value_t = 5)]
        per_task: usize,
        #[arg(long)]
        json: bool,
    },
    /// Demonstrations for the learned models.
    Data {
        #[command(subcommand)]
        action: DataAction,
    },
    /// The project's tokenizer.
    Tokenizer {
        #[command(subcommand)]
        action: TokenizerAction,
    },
}

#[derive(Subcommand)]
enum PolicyAction {
    /// Replace the active policy; a malformed spec is refused and the old policy stays.
    Set {
        spec: String,
        /// Which hop: cot or instruction.
        #[arg(long, default_value = "cot")]
        hop: String,
        #[command(flatten)]
        target: Target,
    },
    /// Print the active policies.
    Get(Target),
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

#[derive(Subcommand)]
enum SimAction {
    /// Write a task's scene as MJCF.
    Export {
        #[arg(long)]
        suite: String,
        #[arg(long)]
        task: u32,
        #[arg(long, default_value = "scene.xml")]
        out: PathBuf,
    },
    /// Check a task file and/or a scene file; errors name the file (MuJoCo's text for scenes).
    Validate {
        #[arg(long)]
        tasks: Option<PathBuf>,
        #[arg(long)]
        scene: Option<PathBuf>,
        /// The task the scene is for.
        #[arg(long, default_value = "object")]
        suite: String,
        #[arg(long, default_value_t = 0)]
        task: u32,
    },
    /// Physics speed per scene (steps per second on one core), a benchmark figure.
    Bench {
        #[arg(long, default_value = "all")]
        suite: String,
        #[arg(long, default_value_t = 42)]
        seed: u64,
        #[arg(long)]
        json: bool,
    },
    /// The scripted expert on every task of a suite, as a success table.
    Check {
        #[arg(long, default_value = "object")]
        suite: String,
        #[arg(long, default_value_t = 20)]
        episodes: u32,
        #[arg(long, default_value_t = 42)]
        seed: u64,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum DataAction {
    /// Roll the expert out on training initial states (the 50 evaluation states held out).
    Collect(cmd::data::CollectRequest),
}

#[derive(Subcommand)]
enum TokenizerAction {
    /// Train the tokenizer on oracle CoTs and write it.
    Train {
        #[arg(long, default_value_os_t = ipc_schema::vocab::default_tokenizer_path())]
        out: PathBuf,
        /// Initial states per task to roll out for the corpus.
        #[arg(long, default_value_t = 6)]
        inits: u32,
    },
}

fn dispatch(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Up(t) => cmd::up::run(&t.load()?),
        Command::Down { stale: true, .. } => cmd::down::stale(),
        Command::Down { target, stale: false } => cmd::down::run(&target.load()?.id),
        Command::Status { target, json } => cmd::status::run(&target.load()?.id, json),
        Command::Policy { action } => match action {
            PolicyAction::Set { spec, hop, target } => cmd::policy::set(&target.load()?.id, &spec, &hop),
            PolicyAction::Get(t) => cmd::policy::get(&t.load()?.id),
            PolicyAction::List => {
                cmd::policy::list();
                Ok(())
            }
            PolicyAction::Bench { tokens, samples } => cmd::corrupt::bench(tokens, samples),
        },
        Command::Run { target, suite, tasks, seeds, episodes, actor, policy, out, json } => {
            let req = cmd::run::RunRequest { suite, tasks, seeds, episodes, actor, policy, out, json };
            cmd::run::run(&target.load()?, &req)
        }
        Command::Demo { episodes, out } => cmd::demo::run(episodes, out.as_deref()),
        Command::Bench { payload_tokens, samples, wait, policies, period_us, no_pin, out, json } => {
            cmd::bench::run(&cmd::bench::BenchRequest {
                payloads: payload_tokens,
                samples,
                waits: wait,
                policies,
                period_us,
                pin: !no_pin,
                out,
                json,
            })
        }
        Command::BenchNode(args) => cmd::bench_node::run(&args),
        Command::Campaign { target, plan, jobs, out } => cmd::campaign::run(&target.load()?, &plan, jobs, &out),
        Command::Report { dir, out, json } => cmd::report::run(&dir, out.as_deref(), json),
        Command::Fidelity { suite, reasoner, actor, per_task, json } => {
            cmd::fidelity::run(&cmd::fidelity::FidelityRequest { suite, reasoner, actor, per_task, json })
        }
        Command::Corrupt { policy, seed, text, tokens, ids } => {
            cmd::corrupt::run(&policy, seed, text.as_deref(), tokens.as_deref(), ids)
        }
        Command::Sim { action: SimAction::Check { suite, episodes, seed, json } } => {
            cmd::sim::check(&suite, episodes, seed, json)
        }
        Command::Sim { action: SimAction::Bench { suite, seed, json } } => cmd::sim::bench(&suite, seed, json),
        Command::Sim { action: SimAction::Export { suite, task, out } } => cmd::sim::export(&suite, task, &out),
        Command::Sim { action: SimAction::Validate { tasks, scene, suite, task } } => {
            cmd::sim::validate(tasks.as_deref(), scene.as_deref(), &suite, task)
        }
        Command::Render { suite, task, seed, episode, camera, steps, out } => {
            cmd::render::run(&suite, task, seed, episode, &camera, steps, &out)
        }
        Command::Train(req) => cmd::train::run(&req),
        Command::Data { action: DataAction::Collect(req) } => cmd::data::collect(&req),
        Command::Tokenizer { action: TokenizerAction::Train { out, inits } } => cmd::tokenizer::train(&out, inits),
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("COTBUS_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    let cli = Cli::parse();
    match dispatch(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cotbus: {e:#}");
            ExitCode::from(1)
        }
    }
}
