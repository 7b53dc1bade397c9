//! `cotbus render`: draw one task's initial state (or the state after N expert steps) to a PNG.

use anyhow::Result;
use cotbus_simulator::render::Renderer;
use cotbus_simulator::{episode, expert, layout, suite, Env, Suite};
use ipc_schema::names::Camera;
use std::path::PathBuf;

/// `cotbus render`.
#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value = "object")]
    pub suite: Suite,
    #[arg(long, default_value_t = 0)]
    pub task: u32,
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    #[arg(long, default_value_t = 0)]
    pub episode: u32,
    /// agentview or wrist.
    #[arg(long, default_value = "agentview")]
    pub camera: Camera,
    /// Expert steps to run before drawing (0: the initial state).
    #[arg(long, default_value_t = 0)]
    pub steps: u32,
    #[arg(long, default_value = "scene.png")]
    pub out: PathBuf,
}

/// Renders (suite, task, seed, episode) from the camera after `--steps` expert steps.
pub fn run(args: &Args) -> Result<()> {
    let Args { suite: s, task, seed, episode: episode_index, camera, steps, ref out } = *args;
    let t = suite::task(s, task)?;
    let mut env = Env::new(t)?;
    env.reset(layout::init_index_for(seed, episode_index));
    if steps > 0 {
        episode::run_episode(&mut env, 0, steps, |_, o| Some(episode::chunk_for(o, expert::expert_chunk(o))));
    }
    let mut renderer = Renderer::new(&mut env)?;
    renderer.save_png(&mut env, camera, out)?;
    println!(
        "{} task {task} ({}), seed {seed}, episode {episode_index}, {camera}: {}",
        s,
        t.instruction,
        out.display()
    );
    Ok(())
}
