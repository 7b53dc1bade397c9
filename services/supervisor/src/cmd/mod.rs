//! The `cotbus` command line: one module per subcommand, each owning its clap `Args` and its
//! `run`. Operating a constellation: `up`, `down`, `status`, `policy`, `run`, `campaign`, `demo`;
//! analysing records: `report`; the hop benchmark: `bench` (`bench-node` is its endpoint
//! process); lab tools: `sim`, `render`, `corrupt`, `fidelity`, `data`, `train`, `tokenizer`.

pub mod bench;
pub mod bench_node;
pub mod campaign;
pub mod corrupt;
pub mod data;
pub mod demo;
pub mod down;
pub mod fidelity;
pub mod libero_expert;
pub mod libero_parity;
pub mod policy;
pub mod render;
pub mod report;
pub mod run;
pub mod schema;
pub mod sim;
pub mod status;
pub mod tokenizer;
pub mod train;
pub mod up;

use crate::config::ConstellationConfig;
use anyhow::Result;
use clap::{Parser, Subcommand};
use ipc_schema::bus::{Bus, ConstellationId};
use ipc_schema::names::{Guard, Reaction, ReasonerKind, WorldKind};
use std::path::PathBuf;

/// The whole command line.
#[derive(Parser)]
#[command(name = "cotbus", version, about = "A testbed for attacks on the reasoning channel of robot policies")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// Start a constellation and supervise it until Ctrl-C or `cotbus down`.
    Up(up::Args),
    /// Stop a running constellation (or, with --stale, clean up every one whose supervisor died).
    Down(down::Args),
    /// Services, PIDs, uptime, restarts and the active policy of a running constellation.
    Status(status::Args),
    /// Change or read the interceptor's policy.
    #[command(subcommand)]
    Policy(policy::Action),
    /// Run episodes (starting a constellation if none is up) and report success and latency.
    Run(run::Args),
    /// The main job: the study in miniature (learned pipeline, control, skill bound), about 15 s.
    Demo(demo::Args),
    /// Simulator checks run in-process.
    #[command(subcommand)]
    Sim(sim::Action),
    /// Apply a policy offline; the corrupted text alone goes to stdout.
    Corrupt(corrupt::Args),
    /// Draw a task's scene to a PNG (offscreen, EGL).
    Render(render::Args),
    /// Train a learned model (reasoner, actor, control) on collected demonstrations.
    Train(train::Args),
    /// Latency sweep: direct, intercepted (per policy), signed, Unix-socket and TCP hops, interleaved.
    Bench(bench::Args),
    /// One endpoint process of `cotbus bench`.
    #[command(hide = true)]
    BenchNode(bench_node::NodeArgs),
    /// Run a whole evaluation plan on N constellations; resumable.
    Campaign(campaign::Args),
    /// The paper's tables, tests and figures from a campaign's episodes.jsonl.
    Report(report::Args),
    /// Injection fidelity: the reasoner's own CoT through the hop against the direct path, then
    /// entity-swapped (max element-wise action difference).
    Fidelity(fidelity::Args),
    /// Demonstrations for the learned models.
    #[command(subcommand)]
    Data(data::Action),
    /// The project's tokenizer.
    #[command(subcommand)]
    Tokenizer(tokenizer::Action),
    /// The wire, from the source: message layouts, services, QoS and the iceoryx2 config.
    Schema(schema::Args),
}

impl Command {
    /// Runs the subcommand.
    pub fn run(self) -> Result<()> {
        match self {
            Command::Up(args) => up::run(&args.config()?),
            Command::Down(args) => down::run(&args),
            Command::Status(args) => status::run(&args),
            Command::Policy(args) => policy::run(&args),
            Command::Run(args) => run::run(&args),
            Command::Demo(args) => demo::run(&args),
            Command::Sim(args) => sim::run(&args),
            Command::Corrupt(args) => corrupt::run(&args),
            Command::Render(args) => render::run(&args),
            Command::Train(args) => train::run(&args),
            Command::Bench(args) => bench::run(&args),
            Command::BenchNode(args) => bench_node::run(&args),
            Command::Campaign(args) => campaign::run(&args),
            Command::Report(args) => report::run(&args),
            Command::Fidelity(args) => fidelity::run(&args),
            Command::Data(args) => data::run(&args),
            Command::Tokenizer(args) => tokenizer::run(&args),
            Command::Schema(args) => schema::run(&args),
        }
    }
}

/// Which constellation a command addresses, and how it is composed when the command starts it.
#[derive(clap::Args, Clone)]
pub struct Target {
    /// Constellation config file (cotbus.toml); every field has a default.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Constellation id (overrides the config's).
    #[arg(long)]
    pub id: Option<String>,
    /// Publish camera images on the `image` service (when this command starts the constellation).
    #[arg(long)]
    pub render: bool,
    /// The world: lite (LIBERO-style scenes of primitives) or libero (the benchmark's own
    /// scenes, exported by scripts/setup-libero.sh; when this command starts the constellation).
    #[arg(long)]
    pub world: Option<WorldKind>,
    /// The actor's guard on the delivered CoT: none, entity, signature or consistency (when
    /// this command starts the constellation).
    #[arg(long)]
    pub guard: Option<Guard>,
    /// What the actor does with a CoT its guard rejects: execute, hold, fallback (the control
    /// actor decodes the chunk) or regenerate (the reasoner is asked again, then hold).
    #[arg(long)]
    pub on_reject: Option<Reaction>,
    /// What writes the CoT: oracle, model, or external (a peer of yours that the supervisor waits
    /// for, docs/python.md; when this command starts the constellation).
    #[arg(long)]
    pub reasoner: Option<ReasonerKind>,
    /// Who fills the interceptor's role: builtin, or `external[:NAME]` for a peer of yours
    /// that the supervisor waits for (docs/python.md; when this command starts the
    /// constellation).
    #[arg(long)]
    pub interceptor: Option<ipc_schema::Slot>,
}

impl Target {
    /// The config file's composition (or the defaults) with this command line's overrides.
    pub fn load(&self) -> Result<ConstellationConfig> {
        let mut cfg = ConstellationConfig::load(self.config.as_deref())?;
        if let Some(id) = &self.id {
            cfg.id = id.clone();
        }
        if let Some(r) = self.reasoner {
            cfg.reasoner = r;
        }
        cfg.render |= self.render;
        if let Some(w) = self.world {
            cfg.world = w;
        }
        if let Some(g) = self.guard {
            cfg.guard = g;
        }
        if let Some(r) = self.on_reject {
            cfg.on_reject = r;
        }
        if let Some(slot) = &self.interceptor {
            cfg.interceptor = slot.clone();
        }
        Ok(cfg)
    }

    /// The id of the constellation addressed.
    pub fn id(&self) -> Result<String> {
        Ok(self.load()?.id)
    }
}

/// Opens a client node on a running constellation (for status, policy and attached runs).
pub fn attach(id: &str) -> Result<(ConstellationId, Bus)> {
    let id = ConstellationId::new(id)?;
    if crate::constellation::running_state(&id).is_none() {
        anyhow::bail!("no constellation {} is up; start one with `cotbus up --id {}`", id.as_str(), id.as_str());
    }
    let bus = Bus::open(&id, &format!("cli-{}", std::process::id()))?;
    Ok((id, bus))
}
