//! `cotbus render`: draw one task's initial state (or the state after N expert steps) to a PNG.

use anyhow::{Context, Result};
use cotbus_simulator::render::Renderer;
use cotbus_simulator::{episode, expert, layout, suite, Env, Suite};
use std::path::Path;

/// Renders (suite, task, seed, episode) from `camera` after `steps` expert steps to `out`.
pub fn run(
    suite_name: &str,
    task: u32,
    seed: u64,
    episode_index: u32,
    camera: &str,
    steps: u32,
    out: &Path,
) -> Result<()> {
    let s = Suite::parse(suite_name).with_context(|| format!("unknown suite {suite_name:?}"))?;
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
